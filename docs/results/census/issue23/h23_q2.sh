#!/bin/sh
# issue 23 item 3, batch 2 (one hold of the shared lock), time-boxed to end by 02:45 UTC (the session's CPU deadline):
# straight census (200 episodes, or as many as fit: compared seed by seed with session8/ over the same seeds),
# the full test suite if 9 min remain, the closed-loop raw soft counts if 7 min remain
OUT=/work/wt_h23/docs/results/census/issue23
RES=/work/wt_h23/benchmarks/results
PY=/work/main/.venv/bin/python
export OMP_NUM_THREADS=1
left() { echo $(( ($(date -u -d 02:45 +%s) - $(date -u +%s)) / 60 )); }
echo "batch2 lock $(date +%T), $(left) min left" >> $OUT/progress.log
N=$(( $(left) * 22 ))
[ $N -gt 200 ] && N=200
if [ $N -ge 40 ]; then
  cd /tmp/h23_new && $PY -m benchmarks.collision_census census --driver model --filter-mode usdc --tasks straight --episodes $N --seed 20000 --out $OUT/straight_model_usdc.json > $OUT/straight_model_usdc.log 2>&1
  echo "straight_model_usdc ($N episodes) rc=$? $(date +%T)" >> $OUT/progress.log
fi
if [ $(left) -ge 9 ]; then
  cd /work/wt_h23 && $PY -m pytest -q -p no:cacheprovider > /tmp/h23_pytest.log 2>&1
  echo "pytest rc=$? $(date +%T)" >> $OUT/progress.log
fi
if [ $(left) -ge 7 ]; then
  for TREE in base new; do
    cd /tmp/h23_$TREE && $PY -m benchmarks.filter_fuzz --closed-loop 15 --seed 20000 --tasks left straight --out $RES/closed_loop_raw_soft_$TREE.json > $RES/closed_loop_raw_soft_$TREE.log 2>&1
    echo "closed loop $TREE rc=$? $(date +%T)" >> $OUT/progress.log
  done
fi
