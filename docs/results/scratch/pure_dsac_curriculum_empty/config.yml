!!python/object/apply:collections.OrderedDict
- - - batch_size
    - 256
  - - buffer_size
    - 300000
  - - callback
    - - sb3_usdc.common.curriculum.DensityCurriculum:
          end_episode: 800
          start:
            initial_vehicle_count: 0
            spawn_probability: 0.0
  - - gamma
    - 0.99
  - - gradient_steps
    - 1
  - - learning_rate
    - 0.0003
  - - learning_starts
    - 5000
  - - monitor_kwargs
    - dict(info_keywords=('arrived', 'crashed'))
  - - n_critics
    - 2
  - - n_quantiles
    - 32
  - - n_timesteps
    - 300000.0
  - - policy
    - MlpPolicy
  - - policy_kwargs
    - dict(net_arch=[256, 256])
  - - tau
    - 0.005
  - - train_freq
    - 1
