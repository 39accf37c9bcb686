#!/usr/bin/env bash
# Second-core work for the aloha-return lowdim-object run (see docs/results.md): once no-PTP has
# trained, the core it used runs h2's and no-PTP's offline measure and evaluations (a second
# experiment process), then the ¼ PTP checkpoint's evaluations, while PTP still trains.
cd /work/main/.cache
E=exp-aloha-return-object
X=./bin/ptpdata-exp
while [ ! -f $E/done/train-h16-noptp.json ]; do sleep 20; done
$X experiment aloha-return --obs lowdim-object --out $E --variants h2,h16-noptp --jobs 1 > /tmp/logs/exp2.log 2>&1
for n in 1 8; do
  python3 tools/run_job.py $E eval-h16-ptp-quarter-s$n $X eval --task aloha-return --policy $E/runs/h16-ptp/checkpoint-10000 --store $E/store --episodes 50 --seed 200000 --samples $n --sampler ddim --denoise-steps 10 --action-steps 4 --threads 1 --out $E/eval/h16-ptp-quarter-s$n --json
done > /tmp/logs/quarter.log 2>&1
