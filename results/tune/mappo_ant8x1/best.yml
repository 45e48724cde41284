# Best trial of the search tune-mappo-ant8x1: e04f337f, final return 893.3 at 301056 steps, run folder /work/tune_logs/mappo/ant8x1_1.
# Its resolved hyperparameters (config.yml) as a section of a hyperparameter file:
#   python train.py --algo mappo --env ant8x1 --seed 0 -conf /work/tune_logs/sweeps/tune-mappo-ant8x1/best.yml
# or, the same with --hyperparams:
#   python train.py --algo mappo --env ant8x1 --seed 0 --hyperparams n_timesteps:300000 n_envs:8 normalize:true eval_freq:50000 eval_episodes:5 save_freq:0 learning_rate:0.0003 n_steps:256 batch_size:64 n_epochs:10 gamma:0.99 gae_lambda:0.95 clip_range:0.2 ent_coef:1e-05 vf_coef:0.5 max_grad_norm:0.5 'policy_kwargs:{"net_arch": [64, 64]}'
ant8x1:
  n_timesteps: 300000
  n_envs: 8
  normalize: true
  eval_freq: 50000
  eval_episodes: 5
  save_freq: 0
  learning_rate: 0.0003
  n_steps: 256
  batch_size: 64
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 1.0e-05
  vf_coef: 0.5
  max_grad_norm: 0.5
  policy_kwargs:
    net_arch:
    - 64
    - 64
