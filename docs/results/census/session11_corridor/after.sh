#!/bin/bash
# after: archive of issue23-corridor $1, shipped model, usdc
C=$1; T=/work/runs/i23/after_$C; O=/work/runs/i23/out_$C; mkdir -p $O
cd $T
OMP_NUM_THREADS=1 flock /work/runs/cpuB.lock /work/main/.venv/bin/python -m benchmarks.filter_fuzz --closed-loop 100 --seed 940000 --tasks left straight right --rows path --modes usdc --out $O/closed_loop_940000.json > $O/closed_loop_940000.log 2>&1
echo "closed loop 940000 rc=$? $(date -u +%T)" >> $O/progress.log
for t in left straight right; do
  OMP_NUM_THREADS=1 flock /work/runs/cpuB.lock /work/main/.venv/bin/python -m benchmarks.collision_census census --driver model --model sb3_usdc/data/usdc_intersection.zip --filter-mode usdc --episodes 200 --seed 20000 --tasks $t --out $O/census/${t}_model_usdc.json > $O/census_${t}.log 2>&1
  echo "census $t rc=$? $(date -u +%T)" >> $O/progress.log
done
OMP_NUM_THREADS=1 flock /work/runs/cpuB.lock /work/main/.venv/bin/python -m benchmarks.filter_fuzz --closed-loop 100 --seed 960000 --tasks left straight right --rows path --modes usdc --out $O/closed_loop_960000.json > $O/closed_loop_960000.log 2>&1
echo "closed loop 960000 rc=$? $(date -u +%T)" >> $O/progress.log
