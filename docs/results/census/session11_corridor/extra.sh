#!/bin/bash
O=/work/runs/i23/extra; mkdir -p $O; PY=/work/main/.venv/bin/python; export OMP_NUM_THREADS=1
cd /work/runs/i23/base && flock /work/runs/cpuB.lock $PY -m benchmarks.filter_fuzz --real 6000 --synthetic 2000 --margins direct --out $O/fuzz_before.json > $O/fuzz_before.log 2>&1
echo "fuzz before rc=$? $(date -u +%T)" >> $O/progress.log
cd /work/runs/i23/after_9cc777a && flock /work/runs/cpuB.lock $PY -m benchmarks.filter_fuzz --real 6000 --synthetic 2000 --margins direct --out $O/fuzz_after.json > $O/fuzz_after.log 2>&1
echo "fuzz after rc=$? $(date -u +%T)" >> $O/progress.log
cd /work/runs/i23/base && flock /work/runs/cpuB.lock $PY -m benchmarks.filter_fuzz --closed-loop 100 --seed 960000 --tasks left straight right --rows path --modes usdc --out $O/closed_loop_960000_before.json > $O/closed_loop_960000_before.log 2>&1
echo "closed loop 960000 before rc=$? $(date -u +%T)" >> $O/progress.log
