preset:
  rank_coef: 1.0
  policy_kwargs.score_scale: 1.0
  policy_kwargs.history_len: 8
