#!/bin/bash
# before census: main cf02f75 (archive), shipped model, usdc, census seeds 20000, 200 per task
cd /work/runs/i23/base
for t in left straight right; do
  OMP_NUM_THREADS=1 flock /work/runs/cpuB.lock /work/main/.venv/bin/python -m benchmarks.collision_census census --driver model --model sb3_usdc/data/usdc_intersection.zip --filter-mode usdc --episodes 200 --seed 20000 --tasks $t --out /work/runs/i23/census_before/${t}_model_usdc.json > /work/runs/i23/census_before/${t}_model_usdc.log 2>&1
  echo "$t rc=$? $(date -u +%T)" >> /work/runs/i23/census_before/progress.log
done
