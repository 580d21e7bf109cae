#!/bin/sh
OUT=/tmp/h22/levers_$(date +%H%M); mkdir -p $OUT
rm -rf /tmp/h22/snap2 && mkdir -p /tmp/h22/snap2
git -C /work/wt_h22 rev-parse HEAD > $OUT/commit.txt
git -C /work/wt_h22 archive HEAD | tar -x -C /tmp/h22/snap2
uptime > $OUT/load.txt
cd /tmp/h22/snap2 && OMP_NUM_THREADS=1 PYTHONPATH=/tmp/h22/snap2 /work/main/.venv/bin/python benchmarks/speed_targets.py --parts levers --rounds 7 --updates 20 > $OUT/levers.txt 2>&1
uptime >> $OUT/load.txt
echo done > $OUT/DONE
