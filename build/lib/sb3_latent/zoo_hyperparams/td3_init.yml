# TD3(I): SB3 TD3 whose actor starts as pi_{z_r} (all weights trainable), 2x1024 critic
# from scratch (paper Section 4 and appendix "Algorithm Implementation"; lr 1e-4).
# Keys are task env ids: these algorithms act on the task env (the BFM: `bfm`, default the
# domain's shipped model).

default: &default
  policy: BFMPolicy
  n_timesteps: 5000
  learning_rate: 0.0001
  batch_size: 256
  gradient_steps: 1
  train_freq: 1
  noise_type: normal
  noise_std: 0.1

sb3_latent/pointmass_maze-reach_top_left-v0: *default
sb3_latent/pointmass_maze-reach_top_right-v0: *default
sb3_latent/pointmass_maze-reach_bottom_left-v0: *default
sb3_latent/pointmass_maze-reach_bottom_right-v0: *default
sb3_latent/pointmass_maze-loop-v0: *default
sb3_latent/pointmass_maze-square-v0: *default
sb3_latent/pointmass_maze-fast_slow-v0: *default

# HumEnv (needs humenv; the BFM: -params bfm:"'<Meta Motivo folder>'"): 20 episodes of 300 steps.
humenv: &humenv
  <<: *default
  n_timesteps: 6000
sb3_latent/humenv-move-ego-0-0-v0: *humenv
sb3_latent/humenv-move-ego-low-0-0-v0: *humenv
sb3_latent/humenv-headstand-v0: *humenv
sb3_latent/humenv-move-ego-0-2-v0: *humenv
sb3_latent/humenv-move-ego-0-4-v0: *humenv
sb3_latent/humenv-move-ego--90-2-v0: *humenv
sb3_latent/humenv-move-ego--90-4-v0: *humenv
sb3_latent/humenv-move-ego-90-2-v0: *humenv
sb3_latent/humenv-move-ego-90-4-v0: *humenv
sb3_latent/humenv-move-ego-180-2-v0: *humenv
sb3_latent/humenv-move-ego-180-4-v0: *humenv
sb3_latent/humenv-move-ego-low-0-2-v0: *humenv
sb3_latent/humenv-move-ego-low--90-2-v0: *humenv
sb3_latent/humenv-move-ego-low-90-2-v0: *humenv
sb3_latent/humenv-move-ego-low-180-2-v0: *humenv
sb3_latent/humenv-jump-2-v0: *humenv
sb3_latent/humenv-rotate-x--5-0.8-v0: *humenv
sb3_latent/humenv-rotate-x-5-0.8-v0: *humenv
sb3_latent/humenv-rotate-y--5-0.8-v0: *humenv
sb3_latent/humenv-rotate-y-5-0.8-v0: *humenv
sb3_latent/humenv-rotate-z--5-0.8-v0: *humenv
sb3_latent/humenv-rotate-z-5-0.8-v0: *humenv
sb3_latent/humenv-raisearms-l-l-v0: *humenv
sb3_latent/humenv-raisearms-l-m-v0: *humenv
sb3_latent/humenv-raisearms-l-h-v0: *humenv
sb3_latent/humenv-raisearms-m-l-v0: *humenv
sb3_latent/humenv-raisearms-m-m-v0: *humenv
sb3_latent/humenv-raisearms-m-h-v0: *humenv
sb3_latent/humenv-raisearms-h-l-v0: *humenv
sb3_latent/humenv-raisearms-h-m-v0: *humenv
sb3_latent/humenv-raisearms-h-h-v0: *humenv
sb3_latent/humenv-crouch-0-v0: *humenv
sb3_latent/humenv-sitonground-v0: *humenv
sb3_latent/humenv-lieonground-up-v0: *humenv
sb3_latent/humenv-lieonground-down-v0: *humenv
sb3_latent/humenv-split-0.5-v0: *humenv
sb3_latent/humenv-split-1-v0: *humenv
sb3_latent/humenv-crawl-0.4-0-u-v0: *humenv
sb3_latent/humenv-crawl-0.4-2-u-v0: *humenv
sb3_latent/humenv-crawl-0.5-0-u-v0: *humenv
sb3_latent/humenv-crawl-0.5-2-u-v0: *humenv
sb3_latent/humenv-crawl-0.4-0-d-v0: *humenv
sb3_latent/humenv-crawl-0.4-2-d-v0: *humenv
sb3_latent/humenv-crawl-0.5-0-d-v0: *humenv
sb3_latent/humenv-crawl-0.5-2-d-v0: *humenv
sb3_latent/humenv-move-ego-0-2-raisearms-l-l-v0: *humenv
sb3_latent/humenv-move-ego-0-2-raisearms-l-m-v0: *humenv
sb3_latent/humenv-move-ego-0-2-raisearms-l-h-v0: *humenv
sb3_latent/humenv-move-ego-0-2-raisearms-m-l-v0: *humenv
sb3_latent/humenv-move-ego-0-2-raisearms-m-m-v0: *humenv
sb3_latent/humenv-move-ego-0-2-raisearms-m-h-v0: *humenv
sb3_latent/humenv-move-ego-0-2-raisearms-h-l-v0: *humenv
sb3_latent/humenv-move-ego-0-2-raisearms-h-m-v0: *humenv
sb3_latent/humenv-move-ego-0-2-raisearms-h-h-v0: *humenv
