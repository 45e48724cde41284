algo: mappo
env: smax_3s5z
env_kwargs: {}
seed: 2
hyperparams:
  n_timesteps: 500000
  n_envs: 8
  normalize: false
  eval_freq: 25000
  eval_episodes: 32
  save_freq: 0
  learning_rate: 0.0005
  n_steps: 200
  batch_size: 400
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.01
  vf_coef: 0.5
  max_grad_norm: 0.5
  policy_kwargs:
    net_arch:
    - 64
    - 64
