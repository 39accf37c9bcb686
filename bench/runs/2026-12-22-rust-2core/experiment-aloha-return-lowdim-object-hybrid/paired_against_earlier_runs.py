# Paired closed-loop comparisons of this run against the two earlier aloha-return runs on the same seeds (python3 THIS_FILE)
import json, statistics, sys, pathlib, subprocess
R = pathlib.Path('/work/main/bench/runs')
runs = {
  'before (minmax)': R/'2026-12-21-rust-2core/experiment-aloha-return-lowdim-object-dropout01/eval',
  'fixes (maxabs)': R/'2026-12-22-rust-2core/experiment-aloha-return-lowdim-object-fixes/eval',
  'hybrid': R/'2026-12-22-rust-2core/experiment-aloha-return-lowdim-object-hybrid/eval',
}
def load(d):
    f = d/'episodes.jsonl'
    if not f.exists(): return None
    return {e['seed']: e for e in map(json.loads, f.read_text().splitlines()) if e}
for row in ['h16-ptp-s1','h16-noptp-s1','h16-ptp-quarter-s1','h16-ptp-best-s1']:
    print('==', row)
    eps = {k: load(v/row) for k, v in runs.items()}
    for k, e in eps.items():
        if e is None: print(' ', k, 'missing'); continue
        oc = {}
        for x in e.values(): oc[x['outcome']] = oc.get(x['outcome'], 0) + 1
        lifts = [x['max_lift'] for x in e.values()]
        print(f"  {k}: {sum(x['success'] for x in e.values())}/{len(e)} outcomes {oc} median lift {statistics.median(lifts):.3f}")
    h = eps['hybrid']
    if h:
        for k in ['before (minmax)', 'fixes (maxabs)']:
            o = eps[k]
            if not o: continue
            w = sum(1 for s in h if h[s]['success'] and not o[s]['success'])
            l = sum(1 for s in h if o[s]['success'] and not h[s]['success'])
            from math import comb
            n = w + l
            p = min(1, 2*sum(comb(n, i) for i in range(max(w,l), n+1))/2**n) if n else 1
            print(f"  hybrid vs {k}: {w} won / {l} lost, p = {p:.3f}")
