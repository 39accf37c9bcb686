#!/usr/bin/env bash
cd /work/main
date -u +"start %FT%TZ" > /work/exp2/aloha-wall.txt
/usr/bin/time -v /work/exp2/bin/ptpdata experiment aloha-return --obs lowdim-object --variants h16-noptp,h16-ptp --dropout 0.1 --obs-norm hybrid --no-verify --jobs 2 --out /work/exp2/aloha-hybrid > /work/exp2/aloha.out 2> /work/exp2/aloha.err
echo "rc=$?" >> /work/exp2/aloha-wall.txt
date -u +"end %FT%TZ" >> /work/exp2/aloha-wall.txt
