"""The shipped models: one default per DMC domain, offline, small, and usable by every latent id."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from sb3_latent import LoLA, ReLA
from sb3_latent.bfm import load_pretrained
from sb3_latent.bfm.pretrained import DEFAULT_PRETRAINED, pretrained_path
from sb3_latent.envs import TASKS, env_id
from sb3_latent.latent_env import latent_env_id

#: The most a shipped model folder may weigh.
MAX_FOLDER_BYTES = 10 * 2**20
LOCOMOTION = ("walker", "cheetah", "quadruped")


@pytest.mark.parametrize("domain", sorted(TASKS))
def test_every_domain_has_a_small_default_model(domain):
    name = DEFAULT_PRETRAINED[domain]
    folder = pretrained_path(name)
    assert sum(path.stat().st_size for path in folder.iterdir()) <= MAX_FOLDER_BYTES
    bfm = load_pretrained(name)
    env = gym.make(env_id(domain, TASKS[domain][0]))
    assert bfm.domain == domain
    assert (bfm.obs_dim, bfm.action_dim) == (env.observation_space.shape[0], env.action_space.shape[0])
    assert bfm.inference_buffer is not None and len(bfm.inference_buffer) > 0
    assert all(torch.isfinite(tensor).all() for tensor in bfm.state_dict().values())


@pytest.mark.slow
@pytest.mark.parametrize("domain", LOCOMOTION)
def test_every_latent_id_builds_with_no_argument(domain):
    z_dim = load_pretrained(DEFAULT_PRETRAINED[domain]).z_dim
    for task in TASKS[domain]:
        env = gym.make(latent_env_id(domain, task))
        z_r = env.unwrapped.z_r_action
        assert env.action_space.shape == (z_dim,) and z_r.shape == (z_dim,) and np.all(np.isfinite(z_r))
        obs, _ = env.reset(seed=0)
        assert env.observation_space.contains(obs)


@pytest.mark.slow
@pytest.mark.parametrize("domain", LOCOMOTION)
def test_lola_and_rela_run_on_the_default_model(domain, tmp_path):
    task = TASKS[domain][0]
    lola = LoLA(
        "BFMPolicy", latent_env_id(domain, task), n_trajectories=4, n_latents_per_state=2, lookahead_horizon=10, seed=0
    )
    lola.learn(200)
    assert lola.num_timesteps >= 200 and np.all(np.isfinite(lola.policy.mu.detach().numpy()))
    rela = ReLA("BFMPolicy", env_id(domain, task), batch_size=32, seed=0)
    rela.learn(100)
    rela.save(tmp_path / "rela")
    assert ReLA.load(tmp_path / "rela").num_timesteps == 100
