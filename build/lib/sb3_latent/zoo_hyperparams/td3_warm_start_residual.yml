# TD3-warm-start(I, R): WSRL with ReLA's frozen + residual critic (paper Table 5).
# Keys are task env ids: these algorithms act on the task env (the BFM: `bfm`, default the
# domain's shipped model).

default: &default
  policy: BFMPolicy
  n_timesteps: 5000
  learning_rate: 0.0001
  batch_size: 256
  gradient_steps: 1
  train_freq: 1
  warm_start_steps: 2000
  noise_type: normal
  noise_std: 0.1

sb3_latent/pointmass_maze-reach_top_left-v0: *default
sb3_latent/pointmass_maze-reach_top_right-v0: *default
sb3_latent/pointmass_maze-reach_bottom_left-v0: *default
sb3_latent/pointmass_maze-reach_bottom_right-v0: *default
sb3_latent/pointmass_maze-loop-v0: *default
sb3_latent/pointmass_maze-square-v0: *default
sb3_latent/pointmass_maze-fast_slow-v0: *default
