algo: rpmat
env: order_game
env_kwargs:
  n_agents: 4
  n_symbols: 4
  episode_length: 4
  reveal: first
seed: 0
hyperparams:
  n_timesteps: 150000
  n_envs: 16
  normalize: false
  normalize_kwargs:
    norm_reward: false
  eval_freq: 10000
  eval_episodes: 32
  save_freq: 0
  learning_rate: 0.0003
  n_steps: 32
  batch_size: 128
  n_epochs: 10
  clip_range: 0.2
  ent_coef: 0.01
  vf_coef: 1.0
  max_grad_norm: 0.5
  gamma: 0.0
  gae_lambda: 0.0
  normalize_values: false
  huber_delta: 10.0
  policy_kwargs:
    n_embd: 64
    n_head: 1
    n_block: 1
    n_roles: 4
    role_hidden: 64
    history_len: 8
    score_form: logit
    tokens: agent_role
    score_scale: 5.0
    rank_places: 1
  rank_coef: 1.0
  distinct_coef: 0.01
  consist_coef: 0.01
  order_ent_coef: 0.0
  order_entropy_target: 0.5
  normalize_advantage: false
