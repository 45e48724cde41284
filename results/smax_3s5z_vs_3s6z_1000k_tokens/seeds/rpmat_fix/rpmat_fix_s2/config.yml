algo: rpmat_fix
env: smax_3s5z_vs_3s6z
env_kwargs: {}
seed: 2
vec_env: auto
hyperparams:
  n_timesteps: 1000000
  n_envs: 32
  normalize: false
  normalize_kwargs:
    norm_reward: false
  eval_freq: 25000
  eval_episodes: 32
  save_freq: 0
  learning_rate: 0.0005
  n_steps: 100
  batch_size: 800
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
    history_len: 8
    score_form: logit
    tokens: agent_role
    score_scale: 5.0
  rank_coef: 0.1
  order_ent_coef: 0.0
  order_entropy_target: 0.5
  clip_range_rank: 0.2
