# TD3-z: plain SB3 TD3 on the latent env (the action is z), 2x1024 actor and critic.
# policy_kwargs is a YAML mapping, not a Python string, so that benchmarks/adaptation.py reads it too.

default: &default
  policy: MlpPolicy
  n_timesteps: 5000
  learning_rate: 0.0001
  batch_size: 256
  learning_starts: 1000
  noise_type: normal
  noise_std: 0.1
  policy_kwargs:
    net_arch: [1024, 1024]

sb3_latent/pointmass_maze-reach_top_left-latent-v0: *default
sb3_latent/pointmass_maze-reach_top_right-latent-v0: *default
sb3_latent/pointmass_maze-reach_bottom_left-latent-v0: *default
sb3_latent/pointmass_maze-reach_bottom_right-latent-v0: *default
sb3_latent/pointmass_maze-loop-latent-v0: *default
sb3_latent/pointmass_maze-square-latent-v0: *default
sb3_latent/pointmass_maze-fast_slow-latent-v0: *default
