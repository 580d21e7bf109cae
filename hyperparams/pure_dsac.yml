# DSAC with an MLP (paper: Pure-DSAC).
# python -m rl_zoo3.train --algo dsac --env sb3_usdc/Intersection-v0 --conf-file hyperparams/pure_dsac.yml --seed 0
sb3_usdc/Intersection-v0:
  # 5 Hz policy, random tasks: the environment's defaults
  policy: 'MlpPolicy'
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
  n_critics: 2
  n_quantiles: 32
  policy_kwargs: "dict(net_arch=[256, 256])"
