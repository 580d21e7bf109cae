#!/bin/bash
# session 11 final checks on main 7e41975: the full suite, then the left turn behind the filter on the fresh seeds (default)
cd /work/wt/final11b || exit 1
export OMP_NUM_THREADS=1 PYTHONPATH=/work/wt/final11b
PY=/work/main/.venv/bin/python
O=/work/runs/s11/followup2
mkdir -p $O
echo "$(date -u +%T) start suite" >> $O/progress.log
$PY -m pytest -q -x -p no:cacheprovider > $O/suite.log 2>&1; echo "$(date -u +%T) done suite rc=$?" >> $O/progress.log
echo "$(date -u +%T) start left_box_fresh_default" >> $O/progress.log
$PY -m benchmarks.collision_census census --driver model --filter-mode usdc --episodes 200 --seed 940000 --tasks left --out $O/left_box_fresh_default.json > $O/left_box_fresh_default.log 2>&1
echo "$(date -u +%T) done left_box_fresh_default" >> $O/progress.log
