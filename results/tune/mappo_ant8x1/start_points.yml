preset:
  learning_rate: 0.0003
  clip_range: 0.2
  n_epochs: 10
  ent_coef: 1.0e-05
  gae_lambda: 0.95
  rollout: 8x256
  minibatches: 32
start 1:
  learning_rate: 0.0005
  clip_range: 0.1
  n_epochs: 5
  ent_coef: 1.0e-05
  gae_lambda: 0.95
  rollout: 20x200
  minibatches: 1
