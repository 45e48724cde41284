# RPMAT: role encoder + RGCA scores + Plackett-Luce order. The transformer settings come from
# transformer.yml; these are the paper's extra loss weights (Eq 13-15).
inherit: transformer

default:
  rank_coef: 1.0          # lambda_Rank: PPO-clip on the order's Plackett-Luce probability (Eq 13)
  distinct_coef: 0.01     # lambda_dist (Eq 6, 14)
  consist_coef: 0.01      # lambda_consist (Eq 7, 14)
  order_ent_coef: 0.0
  policy_kwargs: {n_roles: 4, role_hidden: 64, history_len: 8}

# SMAX: rank-loss weight 0.1 and the rank ratio clipped at 0.05, chosen with MAT's SMAC layout
# (one minibatch, actions clipped at 0.05 too, as PMAT clips both); the layout is now 4
# minibatches with actions clipped at 0.2 (transformer.yml), and the rank clip was kept. At
# weight 1 the rank loss's gradient on the shared encoder is ~14x the policy loss's on
# 3s5z_vs_3s6z (experiments/rank_gradient.py). On SMAX 2s3z (300k steps, seeds 0-2,
# docs/results.md "SMAX 2s3z"): weight 1, clip 0.2: 0.648 +- 0.111 win rate; 0.1, 0.2: 0.775 +- 0.076;
# 0.01, 0.2: 0.642 +- 0.152; 0.1, 0.05: 0.831 +- 0.054. MaMuJoCo and the order game keep 1 and 0.2:
# not measured there.
"smax_*":
  rank_coef: 0.1
  clip_range_rank: 0.05
