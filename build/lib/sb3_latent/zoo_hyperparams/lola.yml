# LoLA (paper Section 3.2, Algorithm 2) on a latent env, keyed by env id.
# `default` is the cpu budget: 20 episodes of interaction (20k env steps, rollouts included).
# Paper values: k = 5 latents per start state, 10 trajectories per update, lookahead
# n in {50, 100, 250}, reset probability p in {0, 0.2, 0.5}, learning rate in {0.05, 0.1};
# the paper's sweep picked per BFM. These values (and the policy's default sigma 0.5) won a
# smaller sweep over the 7 pointmass tasks on the shipped FB: lr {0.05, 0.15} x lookahead
# {100, 250} x reset probability {0, 0.5} x sigma {0.1, 0.25, 0.5} (benchmarks/lola_sweep.sh,
# benchmarks/results/lola_sweep/sweep.md). The optuna sampler covers the paper's grid plus lr 0.15.

default: &default
  policy: BFMPolicy
  n_timesteps: 20000
  learning_rate: 0.15
  n_trajectories: 10
  n_latents_per_state: 5
  lookahead_horizon: 250
  reset_prob: 0.0
  bootstrap: true
  z_init: zero_shot

sb3_latent/pointmass_maze-reach_top_left-latent-v0: *default
sb3_latent/pointmass_maze-reach_top_right-latent-v0: *default
sb3_latent/pointmass_maze-reach_bottom_left-latent-v0: *default
sb3_latent/pointmass_maze-reach_bottom_right-latent-v0: *default
sb3_latent/pointmass_maze-loop-latent-v0: *default
sb3_latent/pointmass_maze-square-latent-v0: *default
sb3_latent/pointmass_maze-fast_slow-latent-v0: *default

# HumEnv (needs humenv; the BFM: a Meta Motivo folder with an inference buffer, --env-kwargs
# bfm:'<folder>', see README "Adapting Meta Motivo"). The paper's HumEnv budget is 20 episodes
# of 300 steps (6000 env steps, rollouts included) and its sweep the grid above, with the
# discount of FB-CPR (0.98, the model's); it does not name the winning cell per BFM, so this
# takes lookahead 100 (a third of an episode; gamma^100 = 0.13 keeps the bootstrap in play),
# lr 0.1 and reset probability 0.2 from that grid.
humenv: &humenv
  <<: *default
  n_timesteps: 6000
  learning_rate: 0.1
  lookahead_horizon: 100
  reset_prob: 0.2
sb3_latent/humenv-move-ego-0-0-latent-v0: *humenv
sb3_latent/humenv-move-ego-low-0-0-latent-v0: *humenv
sb3_latent/humenv-headstand-latent-v0: *humenv
sb3_latent/humenv-move-ego-0-2-latent-v0: *humenv
sb3_latent/humenv-move-ego-0-4-latent-v0: *humenv
sb3_latent/humenv-move-ego--90-2-latent-v0: *humenv
sb3_latent/humenv-move-ego--90-4-latent-v0: *humenv
sb3_latent/humenv-move-ego-90-2-latent-v0: *humenv
sb3_latent/humenv-move-ego-90-4-latent-v0: *humenv
sb3_latent/humenv-move-ego-180-2-latent-v0: *humenv
sb3_latent/humenv-move-ego-180-4-latent-v0: *humenv
sb3_latent/humenv-move-ego-low-0-2-latent-v0: *humenv
sb3_latent/humenv-move-ego-low--90-2-latent-v0: *humenv
sb3_latent/humenv-move-ego-low-90-2-latent-v0: *humenv
sb3_latent/humenv-move-ego-low-180-2-latent-v0: *humenv
sb3_latent/humenv-jump-2-latent-v0: *humenv
sb3_latent/humenv-rotate-x--5-0.8-latent-v0: *humenv
sb3_latent/humenv-rotate-x-5-0.8-latent-v0: *humenv
sb3_latent/humenv-rotate-y--5-0.8-latent-v0: *humenv
sb3_latent/humenv-rotate-y-5-0.8-latent-v0: *humenv
sb3_latent/humenv-rotate-z--5-0.8-latent-v0: *humenv
sb3_latent/humenv-rotate-z-5-0.8-latent-v0: *humenv
sb3_latent/humenv-raisearms-l-l-latent-v0: *humenv
sb3_latent/humenv-raisearms-l-m-latent-v0: *humenv
sb3_latent/humenv-raisearms-l-h-latent-v0: *humenv
sb3_latent/humenv-raisearms-m-l-latent-v0: *humenv
sb3_latent/humenv-raisearms-m-m-latent-v0: *humenv
sb3_latent/humenv-raisearms-m-h-latent-v0: *humenv
sb3_latent/humenv-raisearms-h-l-latent-v0: *humenv
sb3_latent/humenv-raisearms-h-m-latent-v0: *humenv
sb3_latent/humenv-raisearms-h-h-latent-v0: *humenv
sb3_latent/humenv-crouch-0-latent-v0: *humenv
sb3_latent/humenv-sitonground-latent-v0: *humenv
sb3_latent/humenv-lieonground-up-latent-v0: *humenv
sb3_latent/humenv-lieonground-down-latent-v0: *humenv
sb3_latent/humenv-split-0.5-latent-v0: *humenv
sb3_latent/humenv-split-1-latent-v0: *humenv
sb3_latent/humenv-crawl-0.4-0-u-latent-v0: *humenv
sb3_latent/humenv-crawl-0.4-2-u-latent-v0: *humenv
sb3_latent/humenv-crawl-0.5-0-u-latent-v0: *humenv
sb3_latent/humenv-crawl-0.5-2-u-latent-v0: *humenv
sb3_latent/humenv-crawl-0.4-0-d-latent-v0: *humenv
sb3_latent/humenv-crawl-0.4-2-d-latent-v0: *humenv
sb3_latent/humenv-crawl-0.5-0-d-latent-v0: *humenv
sb3_latent/humenv-crawl-0.5-2-d-latent-v0: *humenv
sb3_latent/humenv-move-ego-0-2-raisearms-l-l-latent-v0: *humenv
sb3_latent/humenv-move-ego-0-2-raisearms-l-m-latent-v0: *humenv
sb3_latent/humenv-move-ego-0-2-raisearms-l-h-latent-v0: *humenv
sb3_latent/humenv-move-ego-0-2-raisearms-m-l-latent-v0: *humenv
sb3_latent/humenv-move-ego-0-2-raisearms-m-m-latent-v0: *humenv
sb3_latent/humenv-move-ego-0-2-raisearms-m-h-latent-v0: *humenv
sb3_latent/humenv-move-ego-0-2-raisearms-h-l-latent-v0: *humenv
sb3_latent/humenv-move-ego-0-2-raisearms-h-m-latent-v0: *humenv
sb3_latent/humenv-move-ego-0-2-raisearms-h-h-latent-v0: *humenv
