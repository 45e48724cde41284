algo: mat
env: grf_pass_shoot
env_kwargs: {}
seed: 0
vec_env: dummy
hyperparams:
  n_timesteps: 1000000
  n_envs: 8
  normalize: false
  normalize_kwargs:
    norm_reward: false
  eval_freq: 50000
  eval_episodes: 32
  save_freq: 0
  learning_rate: 0.0005
  n_steps: 200
  batch_size: 400
  n_epochs: 5
  clip_range: 0.2
  ent_coef: 0.01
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
  eval_sampled: true
