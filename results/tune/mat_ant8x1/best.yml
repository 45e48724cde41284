# Best trial of the search tune-mat-ant8x1: eb72f61b, final return 957.6 at 500000 steps, run folder /work/runs_s10/logs/paper/tune_ant/mat/ant8x1_2.
# Its resolved hyperparameters (config.yml) as a section of a hyperparameter file:
#   python train.py --algo mat --env ant8x1 --seed 0 -conf /work/runs_s10/logs/paper/tune_ant/sweeps/tune-mat-ant8x1/best.yml
# or, the same with --hyperparams:
#   python train.py --algo mat --env ant8x1 --seed 0 --hyperparams n_timesteps:500000 n_envs:20 normalize:false 'normalize_kwargs:{"norm_reward": false}' eval_freq:50000 eval_episodes:5 save_freq:100000 learning_rate:0.0005 n_steps:200 batch_size:4000 n_epochs:5 clip_range:0.1 ent_coef:0.0001 vf_coef:1.0 max_grad_norm:0.5 gamma:0.99 gae_lambda:0.95 normalize_values:true huber_delta:10.0 'policy_kwargs:{"n_embd": 64, "n_head": 1, "n_block": 1, "std_bound": 0.5, "log_std_init": -1.0}' clip_range_vf:0.05
ant8x1:
  n_timesteps: 500000
  n_envs: 20
  normalize: false
  normalize_kwargs:
    norm_reward: false
  eval_freq: 50000
  eval_episodes: 5
  save_freq: 100000
  learning_rate: 0.0005
  n_steps: 200
  batch_size: 4000
  n_epochs: 5
  clip_range: 0.1
  ent_coef: 0.0001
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
  clip_range_vf: 0.05
