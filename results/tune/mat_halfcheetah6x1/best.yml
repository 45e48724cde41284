# Best trial of the search tune-mat-halfcheetah6x1: 4922ccf7, final return 2486 at 300000 steps, run folder /work/runs_s9/logs/paper/tune_mat/mat/halfcheetah6x1_9.
# Its resolved hyperparameters (config.yml) as a section of a hyperparameter file:
#   python train.py --algo mat --env halfcheetah6x1 --seed 0 -conf /work/runs_s9/logs/paper/tune_mat/sweeps/tune-mat-halfcheetah6x1/best.yml
# or, the same with --hyperparams:
#   python train.py --algo mat --env halfcheetah6x1 --seed 0 --hyperparams n_timesteps:300000 n_envs:40 normalize:false 'normalize_kwargs:{"norm_reward": false}' eval_freq:50000 eval_episodes:5 save_freq:0 learning_rate:0.0008972612866432509 n_steps:100 batch_size:400 n_epochs:15 clip_range:0.16716280041192538 ent_coef:0.0031497471582762563 vf_coef:1.0 max_grad_norm:0.5 gamma:0.99 gae_lambda:0.95 normalize_values:true huber_delta:10.0 'policy_kwargs:{"n_embd": 64, "n_head": 1, "n_block": 1, "std_bound": 0.5, "log_std_init": -1.0}' clip_range_vf:0.05
halfcheetah6x1:
  n_timesteps: 300000
  n_envs: 40
  normalize: false
  normalize_kwargs:
    norm_reward: false
  eval_freq: 50000
  eval_episodes: 5
  save_freq: 0
  learning_rate: 0.0008972612866432509
  n_steps: 100
  batch_size: 400
  n_epochs: 15
  clip_range: 0.16716280041192538
  ent_coef: 0.0031497471582762563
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
