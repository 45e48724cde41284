algo: mappo
env: ant8x1
env_kwargs: {}
seed: 1
hyperparams:
  n_timesteps: 2000000
  n_envs: 8
  normalize: true
  eval_freq: 50000
  eval_episodes: 5
  save_freq: 100000
  learning_rate: 0.0003
  n_steps: 256
  batch_size: 64
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  policy_kwargs:
    net_arch:
    - 64
    - 64
