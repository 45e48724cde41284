# mat: MAT with agents acting in index order; transformer.yml holds its settings.
# A tuned HalfCheetah 6x1 point is not a preset section: sb3_rpmat/hyperparams/tuned/mat_halfcheetah6x1.yml.
inherit: transformer
