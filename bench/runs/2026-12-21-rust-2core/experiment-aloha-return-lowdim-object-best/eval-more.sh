#!/bin/sh
# 100 more closed-loop seeds (200050-200149, never used by training or tuning) for the ¼ PTP
# checkpoint, 1 and 8 samples, one after the other on one core; same settings as the experiment.
set -e
D=exp-aloha-return-object-best  # run from the folder that holds it
for n in 1 8; do
  bin/ptpdata eval --task aloha-return --policy $D/runs/h16-ptp/checkpoint-10000 --store $D/store \
    --episodes 100 --seed 200050 --samples $n --sampler ddim --denoise-steps 10 --action-steps 4 \
    --threads 1 --out $D/eval-more/h16-ptp-quarter-s$n --json > $D/eval-more-quarter-s$n.json
done
