#!/usr/bin/env bash
# Verification on 100 further seeds (200050-200149) of the final h16 PTP checkpoint of the
# aloha-return rerun: one sample against 8 verified samples, same seeds, one thread each.
set -u
cd /work/exp
E=ptpdata
while [ ! -f aloha-fixes/done/train-h16-ptp.json ]; do sleep 30; done
for s in 1 8; do
  /usr/bin/time -f "%e s wall, %M KiB" $E eval --task aloha-return --policy aloha-fixes/runs/h16-ptp/checkpoint \
    --store aloha-fixes/store --episodes 100 --seed 200050 --samples $s --sampler ddim \
    --denoise-steps 10 --action-steps 4 --threads 1 --out verify/h16-ptp-s$s --json \
    > verify/s$s.out 2> verify/s$s.err &
done
wait
date -u +"verify end %T" >> verify/wall.txt
