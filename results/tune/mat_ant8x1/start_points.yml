preset:
  learning_rate: 5.0e-05
  clip_range: 0.05
  n_epochs: 10
  ent_coef: 0.001
  rollout: 40x100
  minibatches: 40
start 1:
  learning_rate: 0.0005
  clip_range: 0.1
  n_epochs: 5
  ent_coef: 0.0001
  rollout: 20x200
  minibatches: 1
