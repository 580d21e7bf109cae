!!python/object/apply:collections.OrderedDict
- - - batch_size
    - 256
  - - buffer_size
    - 300000
  - - callback
    - - sb3_usdc.common.demonstrations.DemonstrationCallback:
          n_episodes: 200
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
    - AttentionPolicy
  - - policy_kwargs
    - critic_layer_norm: true
      features_extractor_kwargs:
        layer_norm: true
  - - tau
    - 0.005
  - - train_freq
    - 1
