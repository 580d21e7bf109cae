#!/bin/bash
# issue 17, session 11: the waiting point at the first conflict zone again, on the traffic with the widened path test
cd /work/wt/final11 || exit 1
export OMP_NUM_THREADS=1 PYTHONPATH=/work/wt/final11
PY=/work/main/.venv/bin/python
O=/work/runs/s11/wait_final
mkdir -p $O
job() { name=$1; shift; echo "$(date -u +%T) start $name" >> $O/progress.log; $PY docs/results/census/session10/sweep.py $O/$name.json "$@" > $O/$name.log 2>&1; echo "$(date -u +%T) done $name rc=$?" >> $O/progress.log; }
job left_conflict_census left usdc 200 20000 wait_point=conflict
job left_conflict_fresh left usdc 200 940000 wait_point=conflict
job left_box_fresh left usdc 200 940000 wait_point=box
job straight_conflict_census straight usdc 200 20000 wait_point=conflict
