# RPMAT: role encoder + RGCA scores + Plackett-Luce order. The transformer settings come from
# transformer.yml; these are the paper's extra loss weights (Eq 13-15).
inherit: transformer

default:
  rank_coef: 1.0          # lambda_Rank: PPO-clip on the order's Plackett-Luce probability (Eq 13)
  distinct_coef: 0.01     # lambda_dist (Eq 6, 14)
  consist_coef: 0.01      # lambda_consist (Eq 7, 14)
  order_ent_coef: 0.0
  policy_kwargs: {n_roles: 4, role_hidden: 64, history_len: 8}

# SMAX: rank-loss weight 0.1 (at weight 1 the rank loss's gradient on the shared encoder is ~14x
# the policy loss's on 3s5z_vs_3s6z: experiments/rank_gradient.py), Plackett-Luce logits up to 5
# (score_scale) and the rank ratio clipped at 0.2, so the order can move: with logits up to 1, or
# the rank clip at 0.05, the sampled orders stayed uniform (0.99 of log n!). Measured with the
# 4-minibatch layout of transformer.yml (docs/results.md "SMAX 2s3z", "SMAX 3s5z_vs_3s6z"), seeds
# 0-2, win rate, this section against the one before it (weight 0.1, logits up to 1, rank clip 0.05):
#   2s3z at 300k: 0.979 +- 0.016 against 0.981 +- 0.018, orders at 0.89 of log 5! against 1.00;
#   3s5z_vs_3s6z at 1M: 0.806 +- 0.168 (0.569, 0.919, 0.931) against 0.844 +- 0.031 (0.800, 0.869,
#   0.863), 0.8 first reached at 637k in 2 of 3 seeds against 808k in 3 of 3, orders at 0.86 of
#   log 8! against 0.99. MaMuJoCo and the order game keep weight 1, logits up to 1 (the order game:
#   5, transformer.yml) and clip 0.2: on HalfCheetah 6x1 at 300k (seeds 0-2, results/halfcheetah6x1_300k/)
#   this section's settings gave 347 +- 117 against 445 +- 53 with those.
"smax_*":
  rank_coef: 0.1
  clip_range_rank: 0.2
  policy_kwargs: {score_scale: 5.0}
