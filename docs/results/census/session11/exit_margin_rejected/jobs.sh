#!/bin/bash
# issue 17, session 11: the traffic's widened path test, measured (one core, under cpuA.lock)
cd /work/wt/after17 || exit 1
export OMP_NUM_THREADS=1
PY=/work/main/.venv/bin/python
O=/work/runs/s11/after
mkdir -p $O
run() { name=$1; shift; echo "$(date -u +%T) start $name" >> $O/progress.log; $PY -m benchmarks.collision_census "$@" --out $O/$name.json > $O/$name.log 2>&1; echo "$(date -u +%T) done $name" >> $O/progress.log; }
run stops_offsets stops --episodes 400 --seed 20000 --offsets -1.5 -0.75 0.75 1.5
run never_yield census --driver never-yield --filter-mode off --episodes 200 --seed 20000
run stops stops --episodes 200 --seed 20000
run left_model_usdc census --driver model --filter-mode usdc --episodes 200 --seed 20000 --tasks left
run straight_model_usdc census --driver model --filter-mode usdc --episodes 200 --seed 20000 --tasks straight
run right_model_usdc census --driver model --filter-mode usdc --episodes 200 --seed 20000 --tasks right
run expert census --driver expert --filter-mode off --episodes 200 --seed 20000
