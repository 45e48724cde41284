# Shared settings of the transformer presets (rpmat, pmat, rpmat_fix, rpmat_random, mat,
# mat_random): those files say `inherit: transformer` and add their own keys. Not an algorithm.
#
# Sections: `default`, patterns over env names ("smax_*") and env names; an env gets `default`,
# the patterns it matches (in file order), then its own, each merged over the last (policy_kwargs
# merged key by key). Keys: the algorithm's constructor arguments (RPMAT = PPO + rank_coef, distinct_coef,
# consist_coef, order_ent_coef, clip_range_rank, rank_advantage, normalize_values, huber_delta), policy_kwargs
# (RPMATPolicy's), and the experiment keys n_timesteps, n_envs, normalize, normalize_kwargs,
# env_kwargs, eval_freq, eval_episodes, save_freq (frequencies in env steps).
# Schedules: "lin_5e-5" decays linearly to 0.

# MAT's MA-MuJoCo settings (lr 5e-5, 10 epochs, clip 0.05, entropy 0.001, grad norm 0.5,
# gamma 0.99, lambda 0.95, 1 block, 64 wide, 1 head, ValueNorm + Huber 10): 8 envs x 500 steps
# = 4000 samples per update and minibatches of 100 (40 per epoch) by default; the MuJoCo
# sections below use MAT's 40 envs x 100 steps. Budget 1M env steps (the paper: 10M; -n 1e7).
default: &mujoco
  n_timesteps: 1.0e6
  n_envs: 8
  normalize: true
  normalize_kwargs: {norm_reward: false}   # value targets are normalised by RPMAT (normalize_values)
  eval_freq: 50000
  eval_episodes: 5
  save_freq: 200000
  learning_rate: 5.0e-5
  n_steps: 500
  batch_size: 100
  n_epochs: 10
  clip_range: 0.05
  ent_coef: 0.001
  vf_coef: 1.0
  max_grad_norm: 0.5
  gamma: 0.99
  gae_lambda: 0.95
  normalize_values: true
  huber_delta: 10.0
  policy_kwargs: {n_embd: 64, n_head: 1, n_block: 1}

# MaMuJoCo: MAT's own MA-MuJoCo setup (train_mujoco.sh of the official MAT) over the settings
# above: 40 envs x 100 steps = 4000 samples per update in 40 minibatches of 100, the value
# clipped with the policy's clip (0.05), ValueNorm updated per minibatch, Gaussian std bounded
# at 0.5 (start 0.37). Observations: the env z-scores each agent's own (standardize_obs, the
# registry default for MuJoCo), no running statistics on top.
ant8x1: &mat_mujoco
  n_envs: 40
  n_steps: 100
  normalize: false
  clip_range_vf: 0.05
  policy_kwargs: {std_bound: 0.5, log_std_init: -1.0}
ant4x2: *mat_mujoco
ant2x4: *mat_mujoco
halfcheetah6x1: *mat_mujoco
halfcheetah2x3: *mat_mujoco

# MPE simple_spread (3 agents, 25-step episodes, 5 discrete actions): MAT's discrete settings
# (lr 5e-4, entropy 0.01) with PPO's usual clip 0.2; 8 envs x 200 steps per update.
spread:
  n_timesteps: 1.0e6
  eval_freq: 20000
  eval_episodes: 32
  learning_rate: 5.0e-4
  n_steps: 200
  batch_size: 400
  clip_range: 0.2
  ent_coef: 0.01

# The order game is a one-shot game per step: discount 0, so every step is its own bandit
# problem (docs/order_game.md). 16 envs x 32 steps = 512 games per update in minibatches of 128,
# lr 3e-4. No advantage or value-target normalisation: once the team is always right every
# advantage is ~0, and normalising would scale float noise up to unit size. Plackett-Luce
# logits = 5 x scores. Measurements: docs/results.md, "Why the presets' settings are what they are".
order_game:
  n_timesteps: 2.0e5
  n_envs: 16
  normalize: false
  eval_freq: 10000
  eval_episodes: 32
  save_freq: 100000
  learning_rate: 3.0e-4
  n_steps: 32
  batch_size: 128
  n_epochs: 10
  clip_range: 0.2
  ent_coef: 0.01
  gamma: 0.0
  gae_lambda: 0.0
  normalize_advantage: false  # see the note above
  normalize_values: false     # rewards already in [0, 1]
  policy_kwargs: {score_scale: 5.0}

# Google Research Football academy: MAT's GRF learning rate and entropy (lr 5e-4, entropy 0.01),
# 8 envs x 200 steps = 1600 samples per update; but 5 epochs of 4 minibatches of 400 and clip 0.2,
# not MAT's one minibatch and clip 0.05, as in the smax_ sections below (the calibration on grf_3v1:
# docs/results.md, "Google Research Football"). The envs step in a process each (--vec-env auto).
# Each evaluation also plays its 32 episodes with sampled actions (eval_sampled): a greedy GRF policy
# can keep the ball without ever shooting while its sampled actions score.
grf_3v1: &discrete_long
  n_timesteps: 5.0e6
  normalize: false
  eval_freq: 50000
  eval_episodes: 32
  eval_sampled: true
  learning_rate: 5.0e-4
  n_steps: 200
  batch_size: 400
  n_epochs: 5
  clip_range: 0.2
  ent_coef: 0.01
grf_counterattack_easy: *discrete_long
grf_pass_shoot: *discrete_long

# SMAX (every smax_ map): MAT's SMAC rollout, 32 envs x 100 steps = 3200 samples per update, lr
# 5e-4, 5 epochs, entropy 0.01, ValueNorm + Huber 10 (the default section's normalize_values and
# huber_delta), raw observations; but 4 minibatches of 800 per epoch and clip 0.2, not MAT's one
# minibatch and clip 0.05 (the measurements: docs/results.md, "Why the presets' settings are what
# they are"). The envs step as one batched JAX state (--vec-env auto). The paper trains
# 3s5z_vs_3s6z for 10M steps (-n 1e7).
"smax_*":
  n_timesteps: 5.0e6
  n_envs: 32
  normalize: false
  eval_freq: 50000
  eval_episodes: 32
  learning_rate: 5.0e-4
  n_steps: 100
  batch_size: 800
  n_epochs: 5
  clip_range: 0.2
  ent_coef: 0.01
