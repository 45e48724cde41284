# MAPPO: plain SB3 PPO with MAPPOPolicy (shared actor, centralized critic on the state).
# SB3's PPO defaults (lr 3e-4, 2048 samples per update, minibatches of 64, 10 epochs, clip 0.2,
# gamma 0.99, lambda 0.95, vf_coef 0.5, no entropy bonus), with 8 envs x 256 steps = 2048.
# Observations and rewards are normalised (plain PPO has no value normalisation).
# Keys: PPO's constructor arguments, policy_kwargs (MAPPOPolicy's: net_arch, activation_fn,
# ortho_init, log_std_init, critic) and the experiment keys (see transformer.yml).
default: &mujoco
  n_timesteps: 1.0e6
  n_envs: 8
  normalize: true
  eval_freq: 50000
  eval_episodes: 5
  save_freq: 200000
  learning_rate: 3.0e-4
  n_steps: 256
  batch_size: 64
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  policy_kwargs: {net_arch: [64, 64]}

ant8x1: *mujoco
ant4x2: *mujoco
ant2x4: *mujoco
halfcheetah6x1: *mujoco
halfcheetah2x3: *mujoco

spread:
  eval_freq: 20000
  eval_episodes: 32
  n_steps: 200
  batch_size: 400
  ent_coef: 0.01

# one-shot game per step: discount 0 (see transformer.yml); the entropy is summed over agents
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
  normalize_advantage: false  # see the order_game note in transformer.yml

grf_3v1: &discrete_long
  n_timesteps: 5.0e6
  normalize: false
  eval_freq: 50000
  eval_episodes: 32
  eval_sampled: true
  learning_rate: 5.0e-4
  n_steps: 200
  batch_size: 400
  ent_coef: 0.01
grf_counterattack_easy: *discrete_long
grf_pass_shoot: *discrete_long
# SMAX: the GRF settings (8 envs x 200 steps, minibatches of 400), on every smax_ map, with greedy
# evaluations only
"smax_*":
  <<: *discrete_long
  eval_sampled: false
