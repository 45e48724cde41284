algo: pmat
env: ant8x1
env_kwargs: {}
seed: 2
hyperparams:
  n_timesteps: 1000000
  n_envs: 40
  normalize: false
  normalize_kwargs:
    norm_reward: false
  eval_freq: 50000
  eval_episodes: 5
  save_freq: 0
  learning_rate: 5.0e-05
  n_steps: 100
  batch_size: 100
  n_epochs: 10
  clip_range: 0.05
  ent_coef: 0.001
  vf_coef: 1.0
  max_grad_norm: 0.5
  gamma: 0.99
  gae_lambda: 0.95
  normalize_values: true
  huber_delta: 10.0
  policy_kwargs:
    n_embd: 64
    n_head: 1
    n_block: 1
    std_bound: 0.5
    log_std_init: -1.0
  rank_coef: 0.0001
  order_ent_coef: 0.0
  clip_range_vf: 0.05
