# rl-zoo3 hyper-parameters for USDC: python -m rl_zoo3.train --algo usdc --env ENV --conf-file hyperparams/usdc.yml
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
