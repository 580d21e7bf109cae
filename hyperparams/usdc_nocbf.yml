# USDC without the safety filter (paper: USDC w/o CBF).
# python -m rl_zoo3.train --algo usdc --env sb3_usdc/Intersection-v0 --conf-file hyperparams/usdc_nocbf.yml --seed 0
sb3_usdc/Intersection-v0:
  # 5 Hz policy, random tasks: the environment's defaults
  policy: 'AttentionPolicy'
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
