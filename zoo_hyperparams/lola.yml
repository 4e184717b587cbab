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
