#!/bin/bash
# issue 17 item 6: the shipped model's recipe (USDC w/o CBF, AttentionPolicy default = compact + LayerNorm, 200 expert
# episodes half of every batch, seed 0) retrained with the current expert (gap choice of bf05789) on main 1cbd1bb.
cd /work/wt_run
export OMP_NUM_THREADS=1
exec /work/main/.venv/bin/python -m sb3_usdc.baselines usdc-nocbf --seed 0 --steps 80000 --demonstrations 200 \
  -f /work/runs/retrain17/logs --save-freq 10000 --eval-freq -1 --num-threads 1
