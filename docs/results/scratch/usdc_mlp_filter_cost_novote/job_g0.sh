#!/bin/bash
# session 15, issue 18 lever (g): lever (f) (USDC MLP behind the filter + InterventionCost(0.5), store u_RL) with the filter's vote off in training; seed 0
cd /work/runs/s15/wt_g0 || exit 1
export OMP_NUM_THREADS=1
PY=/work/main/.venv/bin/python
O=/work/runs/s15/g_s0
date
$PY -m sb3_usdc.baselines usdc --seed 0 --steps 200000 -f $O --save-freq 10000 --eval-freq -1 --num-threads 1 \
  -params "policy:'MlpPolicy'" "policy_kwargs:dict(net_arch=[256, 256])" "store_executed_action:False" \
  "env_wrapper:[{'sb3_usdc.safety.HOCBFSafetyFilter': {'mode': 'usdc', 'vote': False}}, {'sb3_usdc.safety.InterventionCost': {'weight': 0.5}}]" \
  "callback:['sb3_usdc.safety.SafetyFilterCallback', {'stable_baselines3.common.callbacks.StopTrainingOnMaxEpisodes': {'max_episodes': 2000}}]"
date
M=$(ls $O/usdc/*/sb3_usdc-Intersection-v0.zip | head -1)
$PY -m sb3_usdc.evaluate $M --algo usdc --filter-mode usdc --filter-config '{"vote": false}' --episodes 50 --no-progress --out $O/eval_usdc_novote_s0 > $O/eval_usdc_novote_s0.log 2>&1; date
for mode in direct off usdc; do
  $PY -m sb3_usdc.evaluate $M --algo usdc --filter-mode $mode --episodes 50 --no-progress --out $O/eval_${mode}_s0 > $O/eval_${mode}_s0.log 2>&1; date
done
$PY -m sb3_usdc.evaluate $M --algo usdc --filter-mode usdc --filter-config '{"vote": false}' --episodes 50 --seed 970000 --no-progress --out $O/eval_usdc_novote_fresh_s0 > $O/eval_usdc_novote_fresh_s0.log 2>&1; date
$PY -m sb3_usdc.evaluate $M --algo usdc --filter-mode direct --episodes 50 --seed 970000 --no-progress --out $O/eval_direct_fresh_s0 > $O/eval_direct_fresh_s0.log 2>&1; date
