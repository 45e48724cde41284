# Best trial of the search tune-rpmat_order-halfcheetah6x1: e0c61db5, final return 595.4 at 300000 steps, run folder /work/runs_s9/logs/paper/tune/rpmat/halfcheetah6x1_5.
# Its resolved hyperparameters (config.yml) as a section of a hyperparameter file:
#   python train.py --algo rpmat --env halfcheetah6x1 --seed 0 -conf /work/runs_s9/logs/paper/tune/sweeps/tune-rpmat_order-halfcheetah6x1/best.yml
# or, the same with --hyperparams:
#   python train.py --algo rpmat --env halfcheetah6x1 --seed 0 --hyperparams n_timesteps:300000 n_envs:40 normalize:false 'normalize_kwargs:{"norm_reward": false}' eval_freq:50000 eval_episodes:5 save_freq:0 learning_rate:5e-05 n_steps:100 batch_size:100 n_epochs:10 clip_range:0.05 ent_coef:0.001 vf_coef:1.0 max_grad_norm:0.5 gamma:0.99 gae_lambda:0.95 normalize_values:true huber_delta:10.0 'policy_kwargs:{"n_embd": 64, "n_head": 1, "n_block": 1, "n_roles": 4, "role_hidden": 64, "history_len": 8, "std_bound": 0.5, "log_std_init": -1.0, "score_scale": 1.1819655769629316}' rank_coef:0.1493683554419846 distinct_coef:0.01 consist_coef:0.01 order_ent_coef:0.0 clip_range_vf:0.05
halfcheetah6x1:
  n_timesteps: 300000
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
    n_roles: 4
    role_hidden: 64
    history_len: 8
    std_bound: 0.5
    log_std_init: -1.0
    score_scale: 1.1819655769629316
  rank_coef: 0.1493683554419846
  distinct_coef: 0.01
  consist_coef: 0.01
  order_ent_coef: 0.0
  clip_range_vf: 0.05
