"""Every algorithm runs on the shipped pointmass model for a tiny budget (SB3's test_run.py):
it counts its env steps, leaves the frozen BFM untouched, and moves what it adapts."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from sb3_latent import LoLA
from sb3_latent.bfm import load_pretrained

pytestmark = pytest.mark.usefixtures("needs_shipped_model")


def adapted(model: Any) -> list[torch.Tensor]:
    """What adaptation moves: LoLA's mean latent, ReLA's z, or the actor's weights."""
    if isinstance(model, LoLA):
        return [model.policy.mu.detach().clone()]
    return [p.detach().clone() for p in model.actor.parameters()]


def test_runs_on_the_shipped_model(algo_name, shipped_algos):
    make, steps, updates = shipped_algos[algo_name]
    model = make()
    shipped = load_pretrained("pointmass_maze_fb").state_dict()
    before = adapted(model)
    model.learn(steps)
    assert model.num_timesteps == steps
    assert model._n_updates == updates
    assert any(not torch.equal(a, b) for a, b in zip(before, adapted(model), strict=True)), "nothing was adapted"
    # LoLA and TD3-z reach the BFM through their latent env, the others hold it.
    bfm = model.bfm if hasattr(model, "bfm") else model.get_env().get_attr("unwrapped")[0].bfm
    assert all(torch.equal(bfm.state_dict()[k], v) for k, v in shipped.items()), "the BFM changed"
    obs = model.observation_space.sample()
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == model.action_space.shape and np.all(np.isfinite(action))
