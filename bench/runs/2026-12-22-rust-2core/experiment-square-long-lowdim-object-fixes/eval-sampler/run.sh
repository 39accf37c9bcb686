#!/usr/bin/env bash
# DDPM 100 against the experiment's DDIM 10 (eval/h16-ptp-s1), same checkpoint, same seeds
# 200000-200049, one sample, 4 actions per plan; two halves side by side on one thread each.
set -euo pipefail
E=/work/exp/sq-object-d01
B=/work/main/target/release/ptpdata
cd "$E/eval-sampler"
run() {  # seed episodes out
  "$B" eval --task square-long --policy "$E/runs/h16-ptp/checkpoint" --store "$E/store" --episodes "$2" \
    --seed "$1" --samples 1 --sampler ddpm --denoise-steps 100 --action-steps 4 --threads 1 --out "$3" --json > "$3.json"
}
# half a at once (a core is free while the experiment's last evaluation runs), half b once the
# experiment has finished
date -u +%Y-%m-%dT%H:%M:%SZ > started
run 200000 25 ddpm100-a &
while [ ! -f "$E/results.json" ]; do sleep 10; done
run 200025 25 ddpm100-b & wait
date -u +%Y-%m-%dT%H:%M:%SZ > finished
mkdir -p ddpm100-s1
cat ddpm100-a/episodes.jsonl ddpm100-b/episodes.jsonl > ddpm100-s1/episodes.jsonl
python3 - <<'PY'
import json
a, b = (json.load(open(f"ddpm100-{h}/summary.json")) for h in "ab")
json.dump({"episodes": a["episodes"] + b["episodes"], "successes": a["successes"] + b["successes"],
           "seconds": a["seconds"] + b["seconds"], "halves": [a["seconds"], b["seconds"]]},
          open("ddpm100-s1/summary.json", "w"), indent=2)
PY
