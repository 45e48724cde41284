# RPMAT: role encoder + RGCA scores + Plackett-Luce order. The transformer settings come from
# transformer.yml; these are the paper's extra loss weights (Eq 13-15).
inherit: transformer

default:
  rank_coef: 1.0          # lambda_Rank: PPO-clip on the order's Plackett-Luce probability (Eq 13)
  distinct_coef: 0.01     # lambda_dist (Eq 6, 14)
  consist_coef: 0.01      # lambda_consist (Eq 7, 14)
  order_ent_coef: 0.0       # with order_entropy_target: the learned weight's start (0: 1e-3)
  order_entropy_target: 0.5 # the order's entropy held above this share of log n! (a learned bonus)
  # unbounded order logits; decoder tokens carry the acting agent's o_hat and role vector
  policy_kwargs: {n_roles: 4, role_hidden: 64, history_len: 8, score_form: logit, tokens: agent_role}

# SMAX: a smaller rank-loss weight (less of the rank loss's gradient in the shared encoder),
# Plackett-Luce logits up to 5 (score_scale) and the rank ratio clipped at 0.2, so that the order
# can move away from uniform. MaMuJoCo and the order game keep the default section. Measurements
# behind these values: docs/results.md, "Why the presets' settings are what they are".
"smax_*":
  rank_coef: 0.1
  clip_range_rank: 0.2
  policy_kwargs: {score_scale: 5.0}
