"""Every algorithm runs on the shipped pointmass model for a tiny budget (SB3's test_run.py):
it counts its env steps, leaves the frozen BFM untouched, and moves what it adapts."""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import pytest
import torch

from sb3_latent import LoLA, ReLA, ReLAa, TD3Init, TD3WarmStart, TD3WarmStartResidual, make_td3_z
from sb3_latent.bfm import load_pretrained
from sb3_latent.bfm.pretrained import PRETRAINED_DIR

TASK = "sb3_latent/pointmass_maze-reach_top_left-v0"
LATENT = "sb3_latent/pointmass_maze-reach_top_left-latent-v0"
SMALL = dict(batch_size=32, seed=0)  # batch 256 by default; the critics keep their default widths

pytestmark = pytest.mark.skipif(
    not (PRETRAINED_DIR / "pointmass_maze_fb" / "config.json").is_file(), reason="needs the shipped model"
)

#: name -> (constructor on the shipped model, env steps to learn, updates expected)
ALGOS: dict[str, tuple[Callable[[], Any], int, int]] = {
    "lola": (lambda: LoLA("BFMPolicy", LATENT, seed=0), 5000, 2),
    "rela": (lambda: ReLA("BFMPolicy", TASK, **SMALL), 64, 64),
    "rela-a": (lambda: ReLAa("BFMPolicy", TASK, warm_start_steps=0, **SMALL), 64, 64),
    "td3-i": (lambda: TD3Init("BFMPolicy", TASK, **SMALL), 64, 64),
    "wsrl": (lambda: TD3WarmStart("BFMPolicy", TASK, warm_start_steps=32, **SMALL), 64, 32),
    "wsrl-r": (lambda: TD3WarmStartResidual("BFMPolicy", TASK, warm_start_steps=32, **SMALL), 64, 32),
    "td3-z": (lambda: make_td3_z(LATENT, learning_starts=0, **SMALL), 64, 64),
}


def adapted(model: Any) -> list[torch.Tensor]:
    """What adaptation moves: LoLA's mean latent, ReLA's z, or the actor's weights."""
    if isinstance(model, LoLA):
        return [model.policy.mu.detach().clone()]
    return [p.detach().clone() for p in model.actor.parameters()]


@pytest.mark.parametrize("name", list(ALGOS))
def test_runs_on_the_shipped_model(name):
    make, steps, updates = ALGOS[name]
    model = make()
    shipped = load_pretrained("pointmass_maze_fb").state_dict()
    before = adapted(model)
    model.learn(steps)
    assert model.num_timesteps == steps
    assert model._n_updates == updates
    assert any(not torch.equal(a, b) for a, b in zip(before, adapted(model))), "nothing was adapted"
    # LoLA and TD3-z reach the BFM through their latent env, the others hold it.
    bfm = model.bfm if hasattr(model, "bfm") else model.get_env().get_attr("unwrapped")[0].bfm
    assert all(torch.equal(bfm.state_dict()[k], v) for k, v in shipped.items()), "the BFM changed"
    obs = model.observation_space.sample()
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == model.action_space.shape and np.all(np.isfinite(action))
