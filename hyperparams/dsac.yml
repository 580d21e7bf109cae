# DSAC with the attention network (paper: DSAC).
# python -m rl_zoo3.train --algo dsac --env sb3_usdc/Intersection-v0 --conf-file hyperparams/dsac.yml --seed 0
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
  n_critics: 2
  n_quantiles: 32

Pendulum-v1:
  n_timesteps: 20000
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3
  learning_starts: 1000
  batch_size: 256
  n_critics: 2
  n_quantiles: 32
  policy_kwargs: "dict(net_arch=[64, 64])"
