#!/bin/sh
cd /work/wt_census
export OMP_NUM_THREADS=1 PYTHONPATH=/work/wt_census
P=/work/main/.venv/bin/python
$P /work/runs/sweep.py /work/runs/sweep/gaps025.json left usdc 200 20000 pass_gap=0.25 clear_gap=0.25 > /work/runs/sweep/gaps025.log 2>&1; echo "gaps025 $(date +%T)" >> /work/runs/sweep/progress.log
$P /work/runs/sweep.py /work/runs/sweep/cross295.json left usdc 200 20000 crossing_acceleration=2.95 > /work/runs/sweep/cross295.log 2>&1; echo "cross295 $(date +%T)" >> /work/runs/sweep/progress.log
