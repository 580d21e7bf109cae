#!/bin/sh
# issue 23 item 3, batch 2 (one hold of the shared lock): straight census, closed-loop raw soft counts before / after
OUT=/work/wt_h23/docs/results/census/issue23
RES=/work/wt_h23/benchmarks/results
PY=/work/main/.venv/bin/python
export OMP_NUM_THREADS=1
echo "batch2 lock $(date +%T)" >> $OUT/progress.log
cd /tmp/h23_new && $PY -m benchmarks.collision_census census --driver model --filter-mode usdc --tasks straight --episodes 200 --seed 20000 --out $OUT/straight_model_usdc.json > $OUT/straight_model_usdc.log 2>&1
echo "straight_model_usdc rc=$? $(date +%T)" >> $OUT/progress.log
for TREE in base new; do
  cd /tmp/h23_$TREE && $PY -m benchmarks.filter_fuzz --closed-loop 20 --seed 20000 --tasks left straight --out $RES/closed_loop_raw_soft_$TREE.json > $RES/closed_loop_raw_soft_$TREE.log 2>&1
  echo "closed loop $TREE rc=$? $(date +%T)" >> $OUT/progress.log
done
cd /work/wt_h23 && $PY -m pytest -q -p no:cacheprovider > /tmp/h23_pytest.log 2>&1
echo "pytest rc=$? $(date +%T)" >> $OUT/progress.log
