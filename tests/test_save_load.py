"""Every algorithm saves and loads on the shipped pointmass model (SB3's test_save_load.py):
the loaded model predicts what the saved one did, its zip holds none of the frozen BFM's
weights, and training resumes after the load. The policy alone round-trips too."""

from __future__ import annotations

import json
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch

from sb3_latent import ReLA
from sb3_latent.bfm import load_pretrained

TASK = "sb3_latent/pointmass_maze-reach_top_left-v0"
LATENT = "sb3_latent/pointmass_maze-reach_top_left-latent-v0"
pytestmark = pytest.mark.usefixtures("needs_shipped_model")

#: Algorithms that train a copy of the BFM actor, theirs to save.
ACTOR_COPIES = ("rela-a", "td3-i", "wsrl", "wsrl-r")


def zipped_tensors(archive: zipfile.ZipFile) -> list[torch.Tensor]:
    """The tensors of the policy's state dict inside an SB3 zip."""
    with archive.open("policy.pth") as f:
        return list(torch.load(f, weights_only=True).values())


def test_save_load_on_the_shipped_model(algo_name, shipped_algos, tmp_path):
    name = algo_name
    make, steps, _ = shipped_algos[name]
    model = make()
    model.learn(steps)
    obs = np.stack([model.observation_space.sample() for _ in range(16)])
    action, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "model.zip")

    loaded = type(model).load(tmp_path / "model.zip", env=gym.make(LATENT if name in ("lola", "td3-z") else TASK))
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], action)

    # Only what adaptation learns is saved: the BFM is neither pickled into the zip's data
    # nor copied into the policy's weights (apart from the actor copy some algorithms train).
    frozen = load_pretrained("pointmass_maze_fb").state_dict()
    if name in ACTOR_COPIES:
        frozen = {k: v for k, v in frozen.items() if not k.startswith("actor.")}
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        data = archive.read("data")
        assert "bfm" not in json.loads(data) and len(data) < 100_000
        for saved in zipped_tensors(archive):
            assert not any(saved.shape == v.shape and torch.equal(saved, v) for v in frozen.values())

    updates = loaded._n_updates
    loaded.learn(32, reset_num_timesteps=False)  # LoLA learns in whole updates of 2,500 steps
    assert loaded.num_timesteps >= steps + 32 and loaded._n_updates > updates


def test_a_zip_of_another_algorithm_is_named(tmp_path, shipped_algos):
    """SB3 alone fails on a missing key (LoLA.load of a ReLA zip) or with an unrelated message."""
    from sb3_latent import LoLA

    lola, rela = shipped_algos["lola"][0](), shipped_algos["rela"][0]()
    lola.save(tmp_path / "lola.zip")
    rela.save(tmp_path / "rela.zip")
    with pytest.raises(ValueError, match="rela.zip.*ResidualLatentPolicy"):
        LoLA.load(tmp_path / "rela.zip")
    with pytest.raises(ValueError, match="lola.zip.*LatentGaussianPolicy"):
        ReLA.load(tmp_path / "lola.zip")


@pytest.mark.parametrize("name", ["lola", "rela", "td3-i"])
def test_the_policy_alone_round_trips(name, tmp_path, shipped_algos):
    model = shipped_algos[name][0]()
    model.learn(shipped_algos[name][1])
    model.policy.save(tmp_path / "policy.pth")
    policy = type(model.policy).load(tmp_path / "policy.pth")
    if hasattr(policy, "set_bfm"):
        policy.set_bfm(model.bfm)
    obs = np.stack([model.observation_space.sample() for _ in range(8)])
    np.testing.assert_array_equal(policy.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
