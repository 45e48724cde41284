# PMAT: a learned order from the observation encodings only (no roles), as PMAT's public code
# (NUDT-BI-MARL/PMAT) has it: its scorer (LayerNorm, 2 x Linear-GELU-LayerNorm, Linear with
# output gain 0.01: orders start uniform, set by the preset), scores 9 sigmoid(x) + 1 with order
# probabilities proportional to the scores (score_form "pmat", set by the preset), the greedy
# order by decreasing score, ranking-loss weight 1e-4 on every benchmark, no order entropy term.
# Kept differences: the rank ratio is clipped with clip_range_rank (PMAT: the action clip), and
# the order game's section of transformer.yml raises score_scale to 5 there (probabilities
# proportional to scores ** 5), as for every transformer preset on that game.
inherit: transformer

default:
  rank_coef: 1.0e-4
  order_ent_coef: 0.0
  order_entropy_target: null  # PMAT has no order entropy term
