# mat on MaMuJoCo HalfCheetah 6x1, tuned: the best point of the MAT search
# (results/tune/mat_halfcheetah6x1/, trial 4922ccf7) with its learning rate decayed linearly to 0
# over the run. Everything else is mat.yml's (MAT's MA-MuJoCo settings, as rpmat and pmat get).
# Not a preset: rpmat and pmat have no tuned point, so this file is named on the command line:
#   python train.py --algo mat --env halfcheetah6x1 -conf sb3_rpmat/hyperparams/tuned/mat_halfcheetah6x1.yml
# Its scores beside the untuned ones: docs/results.md, "MA-MuJoCo HalfCheetah 6x1".
inherit: ../mat

halfcheetah6x1:
  learning_rate: lin_8.972612866432509e-4   # the trial's values to the last digit
  clip_range: 0.16716280041192538
  n_epochs: 15
  ent_coef: 0.0031497471582762563
  batch_size: 400                           # 10 minibatches of the 40 x 100 rollout
