#!/usr/bin/env bash
# waits for the aloha-return run, then measures past_act on square-long (quick size, PTP only)
cd /work/main
while ! grep -q "^end" /work/exp2/aloha-wall.txt 2>/dev/null; do sleep 20; done
B=/work/exp2/bin2/ptpdata
COMMON="square-long --obs lowdim-object --quick --variants h16-ptp --no-verify --eval-episodes 50 --jobs 1"
date -u +"start %FT%TZ" > /work/exp2/pa-wall.txt
( /usr/bin/time -v $B experiment $COMMON --past-act --out /work/exp2/pa-with > /work/exp2/pa-with.out 2> /work/exp2/pa-with.err; echo "with rc=$?" >> /work/exp2/pa-wall.txt; date -u +"with end %FT%TZ" >> /work/exp2/pa-wall.txt ) &
while ! [ -f /work/exp2/pa-with/done/collect.json ]; do sleep 10; done
( /usr/bin/time -v $B experiment $COMMON --store /work/exp2/pa-with/store --out /work/exp2/pa-without > /work/exp2/pa-without.out 2> /work/exp2/pa-without.err; echo "without rc=$?" >> /work/exp2/pa-wall.txt; date -u +"without end %FT%TZ" >> /work/exp2/pa-wall.txt ) &
wait
