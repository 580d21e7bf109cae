# rl-zoo3 hyper-parameters for DSAC: python -m rl_zoo3.train --algo dsac --env ENV --conf-file hyperparams/dsac.yml
Pendulum-v1:
  n_timesteps: 20000
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3
  learning_starts: 1000
  batch_size: 256
  n_critics: 2
  n_quantiles: 32
  policy_kwargs: "dict(net_arch=[64, 64])"
