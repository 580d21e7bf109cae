#!/bin/bash
# session 15: lever (g)'s models behind their own filter (usdc, vote off), 200 episodes per task at 10 Hz, seeds 10000+ (Table I's protocol)
cd /work/runs/s15/wt_g0 || exit 1
export OMP_NUM_THREADS=1
PY=/work/main/.venv/bin/python
G=/work/main/docs/results/scratch/usdc_mlp_filter_cost_novote
O=/work/runs/s15/t200; mkdir -p $O
s=$1
$PY -m sb3_usdc.evaluate $G/s$s/models/usdc_mlp_filter_cost_novote_s$s.zip --algo usdc --filter-mode usdc --filter-config '{"vote": false}' --episodes 200 --no-progress --out $O/eval_usdc_novote_200_s$s > $O/eval_usdc_novote_200_s$s.log 2>&1
date
