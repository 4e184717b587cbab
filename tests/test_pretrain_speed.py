"""benchmarks/pretrain_speed.py --reference: the side-by-side timing against a reference FB agent.

The real reference (Meta Motivo's FBAgent) is not shipped, so these tests stand small fake
``metamotivo`` packages in its place: one whose networks are ours at the comparison sizes and
whose update checks what it reads of the replay, and one with other sizes."""

import dataclasses
import importlib.util
import re
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from sb3_latent.bfm import OfflineReplay

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "pretrain_speed.py"

SAME_SIZES = """
import types

import torch
from sb3_latent.bfm.fb import FBModel

class _Model:
    def __init__(self, obs_dim, action_dim, config):
        ours = FBModel(obs_dim, action_dim, config)
        self._forward_map, self._backward_map, self._actor = ours.forward_net, ours.backward_net, ours.actor
        self._obs_normalizer = torch.nn.Identity()

class FBAgent:
    updates = []
    kwargs = None

    def __init__(self, **kwargs):
        import sys
        sys.path.insert(0, {benchmarks!r})
        from pretrain_speed import comparison_config
        print("a line the benchmark must keep out of its output")
        FBAgent.kwargs = kwargs
        train = {{"discount": None, "fb_pessimism_penalty": 0.0, "actor_pessimism_penalty": 0.5, **kwargs["train"]}}
        self.cfg = types.SimpleNamespace(train=types.SimpleNamespace(**train))
        self._model = _Model(kwargs["model"]["obs_dim"], kwargs["model"]["action_dim"], comparison_config())

    def update(self, replay_buffer, step):
        batch = replay_buffer["train"].sample(self.cfg.train.batch_size)
        n = self.cfg.train.batch_size
        assert batch["observation"].shape == (n, 4) and batch["next"]["observation"].shape == (n, 4)
        assert batch["action"].shape == (n, 2)
        assert batch["next"]["terminated"].shape == (n, 1) and batch["next"]["terminated"].dtype == torch.bool
        FBAgent.updates.append(step)
"""

OTHER_SIZES = """
import types

import torch

class _Model:
    def __init__(self):
        self._forward_map, self._backward_map = torch.nn.Linear(4, 8), torch.nn.Linear(4, 8)
        self._actor = torch.nn.Linear(4, 2)
        self._obs_normalizer = torch.nn.Identity()

class FBAgent:
    def __init__(self, **kwargs):
        self.cfg = types.SimpleNamespace(train=types.SimpleNamespace(**kwargs["train"]))
        self._model = _Model()
"""


@pytest.fixture
def pretrain_speed(monkeypatch):
    """The script as a module; sys.path and the fake ``metamotivo`` modules are undone after the test."""
    monkeypatch.setattr(sys, "path", list(sys.path))
    spec = importlib.util.spec_from_file_location("pretrain_speed", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    yield module
    # The fake agents import the script under its own name and put metamotivo in sys.modules.
    for name in [name for name in sys.modules if name in ("metamotivo", "pretrain_speed") or name.startswith("metamotivo.")]:
        del sys.modules[name]


def fake_reference(root: Path, source: str) -> Path:
    package = root / "metamotivo" / "fb"
    package.mkdir(parents=True)
    (root / "metamotivo" / "__init__.py").write_text("")
    (package / "__init__.py").write_text("")
    (package / "agent.py").write_text(textwrap.dedent(source))
    return root


def test_reference_missing_is_named(pretrain_speed, tmp_path):
    with pytest.raises(SystemExit, match=r"no metamotivo/fb/agent.py there"):
        pretrain_speed.reference_agent(tmp_path, pretrain_speed.comparison_config())


def test_reference_with_other_sizes_is_refused(pretrain_speed, tmp_path):
    root = fake_reference(tmp_path, OTHER_SIZES)
    with pytest.raises(SystemExit, match=r"forward_net has 373960 parameters here and 40 in the reference"):
        pretrain_speed.reference_agent(root, pretrain_speed.comparison_config())


def test_reference_towers_must_be_half_the_width(pretrain_speed, tmp_path):
    config = dataclasses.replace(pretrain_speed.comparison_config(), embedding_dim=256)
    with pytest.raises(SystemExit, match=r"towers are hidden / 2 = 128 wide, the config's 256"):
        pretrain_speed.reference_agent(fake_reference(tmp_path, OTHER_SIZES), config)


def test_reference_is_asked_for_the_comparison_sizes_and_losses(pretrain_speed, tmp_path):
    root = fake_reference(tmp_path, SAME_SIZES.format(benchmarks=str(SCRIPT.parent)))
    config = pretrain_speed.comparison_config()
    pretrain_speed.reference_agent(root, config)
    kwargs = sys.modules["metamotivo.fb.agent"].FBAgent.kwargs
    model, archi = kwargs["model"], kwargs["model"]["archi"]
    assert (model["obs_dim"], model["action_dim"], model["norm_obs"], archi["z_dim"]) == (4, 2, False, config.z_dim)
    assert (archi["f"]["hidden_dim"], archi["f"]["num_parallel"], archi["actor"]["hidden_dim"]) == (
        config.hidden_dim,
        2,
        config.hidden_dim,
    )
    assert (archi["b"]["hidden_dim"], archi["b"]["hidden_layers"]) == (config.backward_hidden_dim, config.backward_layers)
    # Its pessimism penalties weigh |head_1 - head_2|, ours half of it.
    assert kwargs["train"] == {
        "batch_size": config.batch_size,
        "discount": config.discount,
        "fb_pessimism_penalty": config.target_pessimism / 2,
        "actor_pessimism_penalty": config.actor_pessimism / 2,
    }


def test_reference_replay_gives_what_fbagent_reads(pretrain_speed):
    rng = np.random.default_rng(0)
    obs, next_obs = rng.normal(size=(64, 4)).astype(np.float32), rng.normal(size=(64, 4)).astype(np.float32)
    discount = (np.arange(64) % 3 != 0).astype(np.float32)  # every third transition terminal
    replay = OfflineReplay(obs, rng.uniform(-1, 1, (64, 2)).astype(np.float32), next_obs, discount)
    batch = pretrain_speed._ReferenceReplay(replay, torch.Generator().manual_seed(0))["train"].sample(32)
    rows = [int(np.flatnonzero((obs == row.numpy()).all(1))[0]) for row in batch["observation"]]
    assert torch.equal(batch["next"]["observation"], torch.from_numpy(next_obs[rows]))
    assert torch.equal(batch["next"]["terminated"], torch.from_numpy(discount[rows] == 0)[:, None])
    assert batch["next"]["terminated"].any() and not batch["next"]["terminated"].all()
    with pytest.raises(KeyError, match="only 'train'"):
        pretrain_speed._ReferenceReplay(replay, torch.Generator())["test"]


def test_side_by_side_times_both_and_prints_the_ratio(pretrain_speed, tmp_path, capsys):
    root = fake_reference(tmp_path, SAME_SIZES.format(benchmarks=str(SCRIPT.parent)))
    pretrain_speed.compare_with_reference(root, seconds=0.05, repeats=2)
    out = capsys.readouterr().out
    updates = sys.modules["metamotivo.fb.agent"].FBAgent.updates
    # 5 warm-up updates and one counted for FLOPs, then at least one per window, with increasing step counts.
    assert len(updates) >= 8 and updates == sorted(set(updates))
    assert "a line the benchmark must keep out of its output" not in out
    assert "| sb3_latent FBTrainer | 3.42 |" in out and f"| reference FBAgent ({root.name}) | 0.00 |" in out
    # The fake reference does no work, so ours / reference is far below 1.
    ratio = float(re.search(r"ours / reference over 2 pairs of 0.05 s windows: median ([0-9.]+)x", out).group(1))
    assert ratio < 0.5
