preset:
  learning_rate: 5.0e-05
  clip_range: 0.05
  n_epochs: 10
  ent_coef: 0.001
  rollout: 40x100
  minibatches: 40
