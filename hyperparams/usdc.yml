# USDC with the safety filter (paper: USDC), from scratch without expert data.
# python -m rl_zoo3.train --algo usdc --env sb3_usdc/Intersection-v0 --conf-file hyperparams/usdc.yml --seed 0
sb3_usdc/Intersection-v0:
  # 5 Hz policy, random tasks: the environment's defaults.
  # The from-scratch recipe of issue 18 (docs/results/scratch/README.md, "Lever (g)"): an MLP, the policy's own action
  # u_RL in the replay buffer, a cost for the filter's corrections and no critic vote (E31); the last two are ours.
  # The paper's attention network behind the filter from scratch is untested: -params "policy:'AttentionPolicy'"
  policy: 'MlpPolicy'
  policy_kwargs: "dict(net_arch=[256, 256])"
  n_timesteps: !!float 3e5
  learning_rate: !!float 3e-4
  buffer_size: 300000
  learning_starts: 5000
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  train_freq: 1
  gradient_steps: 1
  # episode outcomes, off-road collisions and the task in the monitor files (python -m sb3_usdc.plots curves ...)
  monitor_kwargs: "dict(info_keywords=('arrived', 'crashed', 'offroad', 'task'))"
  n_critics: 5
  n_quantiles: 32
  cvar_beta: 0.25
  prior_scale: 1.0
  bootstrap_prob: 0.8
  # the critics learn the value of asking for u_RL behind the filter (InterventionCost needs it)
  store_executed_action: False
  # the HOCBF safety filter in USDC mode (E24-E30: the margin tightens with sigma_JU), wired to the model by the
  # callback; vote False executes the filter's action wherever it corrected u_RL (the paper's vote, E31, would let
  # u_RL through unfiltered: test such models with --filter-config '{"vote": false}', as python -m sb3_usdc.table1 does)
  env_wrapper:
    - sb3_usdc.safety.HOCBFSafetyFilter:
        mode: usdc
        vote: False
    # reward -= 0.5 * ||u_executed - u_RL||^2 (ours): the actor learns what the filter corrects
    - sb3_usdc.safety.InterventionCost:
        weight: 0.5
  callback:
    - sb3_usdc.safety.SafetyFilterCallback

Pendulum-v1:
  n_timesteps: 20000
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3
  learning_starts: 1000
  batch_size: 256
  n_critics: 5
  n_quantiles: 32
  cvar_beta: 0.25
  prior_scale: 1.0
  bootstrap_prob: 0.8
  policy_kwargs: "dict(net_arch=[64, 64])"
