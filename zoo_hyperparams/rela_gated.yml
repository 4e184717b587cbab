# ReLA with the return gate (sb3_latent.rela.remedies.ReturnGate), the early-drop remedy of
# benchmarks/results/return_gate_long/summary.md: the deployed z changes only when a candidate's
# 3 training episodes return at least the deployed one's. Not a paper row (the paper's ReLA is
# zoo_hyperparams/rela.yml, the default config): pass it with
#   python -m sb3_latent.train --algo rela --env <task id> -conf zoo_hyperparams/rela_gated.yml
# The gate needs one env (n_envs 1, the default). 50 episodes, as the gate's long runs (with k=3
# it holds z_r for its first 3 episodes, then tests a candidate every 3); the rest is rela.yml's default.

default: &default
  policy: BFMPolicy
  n_timesteps: 50000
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
  return_gate: true
  return_gate_episodes: 3

sb3_latent/pointmass_maze-reach_top_left-v0: *default
sb3_latent/pointmass_maze-reach_top_right-v0: *default
sb3_latent/pointmass_maze-reach_bottom_left-v0: *default
sb3_latent/pointmass_maze-reach_bottom_right-v0: *default
sb3_latent/pointmass_maze-loop-v0: *default
sb3_latent/pointmass_maze-square-v0: *default
sb3_latent/pointmass_maze-fast_slow-v0: *default
