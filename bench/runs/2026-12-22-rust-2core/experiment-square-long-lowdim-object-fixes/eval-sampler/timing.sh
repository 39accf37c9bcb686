#!/usr/bin/env bash
# Cost per episode, one evaluation at a time (the other core ran a nice'd build): DDIM 10 and
# DDPM 100 on the same 4 seeds, twice each, from the experiment directory's eval-sampler/.
for k in ddim:10 ddpm:100 ddim:10 ddpm:100; do s=${k%%:*}; n=${k##*:}
  ptpdata eval --task square-long --policy ../runs/h16-ptp/checkpoint --store ../store --episodes 4 --seed 200000 \
    --samples 1 --sampler $s --denoise-steps $n --action-steps 4 --threads 1 --out timing-$s-$RANDOM --json > /dev/null
done
