algo: mat
env: order_game
env_kwargs:
  n_agents: 4
  n_symbols: 4
  episode_length: 4
  reveal: first
seed: 2
vec_env: auto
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
    tokens: agent
  normalize_advantage: false
