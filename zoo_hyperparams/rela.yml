# ReLA (paper Section 3.1, Algorithm 1): TD3 on z with the frozen psi^T w_r critic plus a
# 2x64 residual critic. Paper: lr 1e-4, UTD in {1, 4, 8}, actor update every {1, 4} steps,
# warm start {0, 5000} steps (not swept by -optimize at this budget: see sb3_latent.zoo).
# `default` is the cpu budget (5 episodes: ReLA trains at tens of steps/s on 2 CPU cores).
# Keys are task env ids: these algorithms act on the task env (the BFM: `bfm`, default the
# domain's shipped model).

default: &default
  policy: BFMPolicy
  n_timesteps: 5000
  learning_rate: 0.0001
  batch_size: 256
  gradient_steps: 1
  train_freq: 1
  policy_delay: 1
  warm_start_steps: 0
  noise_type: normal
  noise_std: 0.1
  residual_critic: true
  z_init: zero_shot

sb3_latent/pointmass_maze-reach_top_left-v0: *default
sb3_latent/pointmass_maze-reach_top_right-v0: *default
sb3_latent/pointmass_maze-reach_bottom_left-v0: *default
sb3_latent/pointmass_maze-reach_bottom_right-v0: *default
sb3_latent/pointmass_maze-loop-v0: *default
sb3_latent/pointmass_maze-square-v0: *default
sb3_latent/pointmass_maze-fast_slow-v0: *default
