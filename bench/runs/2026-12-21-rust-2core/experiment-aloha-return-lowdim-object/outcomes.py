# Per-row outcomes and where the carries went, from eval*/NAME/episodes.jsonl: python3 outcomes.py DIR
import json, sys, glob, collections, os
for d in sorted(glob.glob(sys.argv[1] + "/eval*/*/episodes.jsonl")):
    eps = [json.loads(l) for l in open(d)]
    oc = collections.Counter(e["outcome"] for e in eps)
    went = [e for e in eps if e.get("went_to") is not None]
    right = sum(1 for e in went if e["went_to"] == e["target_mode"])
    to = collections.Counter(e["went_to"] for e in went)
    print(os.path.basename(os.path.dirname(d)), len(eps), dict(oc), f"reached {right}/{len(went)} right; went_to {dict(to)}")
