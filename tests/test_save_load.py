"""Every algorithm saves and loads on the shipped pointmass model (SB3's test_save_load.py):
the loaded model predicts what the saved one did, its zip holds none of the frozen BFM's
weights, and training resumes after the load."""

from __future__ import annotations

import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch

from sb3_latent.bfm import load_pretrained
from test_run import ALGOS, LATENT, TASK


def zipped_tensors(path) -> list[torch.Tensor]:
    """The tensors of the policy's state dict inside an SB3 zip."""
    with zipfile.ZipFile(path) as archive, archive.open("policy.pth") as f:
        return list(torch.load(f, weights_only=True).values())


@pytest.mark.parametrize("name", list(ALGOS))
def test_save_load_on_the_shipped_model(name, tmp_path):
    make, steps, _ = ALGOS[name]
    model = make()
    model.learn(steps)
    obs = np.stack([model.observation_space.sample() for _ in range(16)])
    action, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "model.zip")

    loaded = type(model).load(tmp_path / "model.zip", env=gym.make(LATENT if name in ("lola", "td3-z") else TASK))
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], action)

    # Only what adaptation learns is saved: no tensor of the zip is one of F's or B's (the
    # actor copy that TD3 (I) and ReLA-a train is theirs to save).
    frozen = {k: v for k, v in load_pretrained("pointmass_maze_fb").state_dict().items() if not k.startswith("actor.")}
    for saved in zipped_tensors(tmp_path / "model.zip"):
        assert not any(saved.shape == v.shape and torch.equal(saved, v) for v in frozen.values())

    loaded.learn(32, reset_num_timesteps=False)
    assert loaded.num_timesteps == steps + 32 or name == "lola"  # LoLA learns in whole updates
