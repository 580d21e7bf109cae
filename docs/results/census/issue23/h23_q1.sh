#!/bin/sh
# issue 23 item 3, batch 1 (run under one hold of the shared lock): left census, fuzz before / after
OUT=/work/wt_h23/docs/results/census/issue23
RES=/work/wt_h23/benchmarks/results
PY=/work/main/.venv/bin/python
export OMP_NUM_THREADS=1
echo "batch1 lock $(date +%T)" >> $OUT/progress.log
cd /tmp/h23_new && $PY -m benchmarks.collision_census census --driver model --filter-mode usdc --tasks left --episodes 200 --seed 20000 --out $OUT/left_model_usdc.json > $OUT/left_model_usdc.log 2>&1
echo "left_model_usdc rc=$? $(date +%T)" >> $OUT/progress.log
cd /tmp/h23_base && $PY -m benchmarks.filter_fuzz --real 6000 --synthetic 2000 --margins direct --out $RES/filter_fuzz_issue23_before.json > $RES/filter_fuzz_issue23_before.log 2>&1
echo "fuzz before rc=$? $(date +%T)" >> $OUT/progress.log
cd /tmp/h23_new && $PY -m benchmarks.filter_fuzz --real 6000 --synthetic 2000 --margins direct --out $RES/filter_fuzz_issue23_after.json > $RES/filter_fuzz_issue23_after.log 2>&1
echo "fuzz after rc=$? $(date +%T)" >> $OUT/progress.log
