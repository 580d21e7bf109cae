#!/bin/bash
# session 15: lever (g) and (f) models without the vote at their training rate (5 Hz), 50 episodes per task, seeds 10000+
cd /work/runs/s15/wt_g0 || exit 1
export OMP_NUM_THREADS=1
PY=/work/main/.venv/bin/python
for p in $(cat /work/runs/s15/job_pids); do while kill -0 $p 2>/dev/null; do sleep 10; done; done
G=/work/main/docs/results/scratch/usdc_mlp_filter_cost_novote
F=/work/main/docs/results/scratch/usdc_mlp_filter_cost
O=/work/runs/s15/hz5; mkdir -p $O
run() { $PY -m sb3_usdc.evaluate $1 --algo usdc --filter-mode usdc --filter-config '{"vote": false}' --episodes 50 --env-config '{"policy_frequency": 5}' --no-progress --out $O/$2 > $O/$2.log 2>&1; }
run $G/s0/models/usdc_mlp_filter_cost_novote_s0.zip eval_usdc_novote_5hz_g_s0 &
run $G/s1/models/usdc_mlp_filter_cost_novote_s1.zip eval_usdc_novote_5hz_g_s1
wait
run $F/s0/models/usdc_mlp_filter_cost_s0.zip eval_usdc_novote_5hz_f_s0 &
run $F/s1/models/usdc_mlp_filter_cost_s1.zip eval_usdc_novote_5hz_f_s1
wait
date
