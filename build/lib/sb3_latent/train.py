"""``python -m sb3_latent.train --algo lola --env sb3_latent/pointmass_maze-reach_top_left-latent-v0``:
rl-zoo3's training CLI with our algorithms, envs and ``zoo_hyperparams/`` (see :mod:`sb3_latent.zoo`)."""

from rl_zoo3.train import train

from sb3_latent.zoo import run_zoo_script

if __name__ == "__main__":
    run_zoo_script(train)
