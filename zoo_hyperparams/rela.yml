# ReLA (paper Section 3.1, Algorithm 1): TD3 on z with the frozen psi^T w_r critic plus a
# 2x64 residual critic. Paper: lr 1e-4, UTD in {1, 4, 8}, actor update every {1, 4} steps,
# warm start {0, 5000} steps (not swept by -optimize at this budget: see sb3_latent.zoo).
# `default` is the cpu budget (5 episodes: ReLA trains at tens of steps/s on 2 CPU cores).
# The gated variant (return_gate, an early-drop remedy the paper does not have; see
# benchmarks/results/rela_remedies.md) is a second config: -conf zoo_hyperparams/rela_gated.yml.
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

# HumEnv (needs humenv; the BFM: -params bfm:"'<Meta Motivo folder>'"): 20 episodes of 300 steps.
# Meta Motivo models offer no state-only parts for the replay cache: the buffer stores the base
# values only (cache_next_state_parts: false).
humenv: &humenv
  <<: *default
  n_timesteps: 6000
  replay_buffer_kwargs: dict(cache_next_state_parts=False)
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
