!!python/object/apply:collections.OrderedDict
- - - batch_size
    - 256
  - - bootstrap_prob
    - 0.8
  - - buffer_size
    - 300000
  - - callback
    - - sb3_usdc.safety.SafetyFilterCallback
      - stable_baselines3.common.callbacks.StopTrainingOnMaxEpisodes:
          max_episodes: 2000
  - - cvar_beta
    - 0.25
  - - env_wrapper
    - - sb3_usdc.safety.HOCBFSafetyFilter:
          mode: usdc
          vote: false
      - sb3_usdc.safety.InterventionCost:
          weight: 0.5
  - - gamma
    - 0.99
  - - gradient_steps
    - 1
  - - learning_rate
    - 0.0003
  - - learning_starts
    - 5000
  - - monitor_kwargs
    - dict(info_keywords=('arrived', 'crashed', 'offroad', 'task'))
  - - n_critics
    - 5
  - - n_quantiles
    - 32
  - - n_timesteps
    - 300000.0
  - - policy
    - MlpPolicy
  - - policy_kwargs
    - net_arch:
      - 256
      - 256
  - - prior_scale
    - 1.0
  - - store_executed_action
    - false
  - - tau
    - 0.005
  - - train_freq
    - 1
