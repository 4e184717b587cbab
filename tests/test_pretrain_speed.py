"""benchmarks/pretrain_speed.py --reference: the side-by-side timing against a reference FB agent.

The real reference (Meta Motivo's FBAgent) is not shipped, so these tests stand small fake
``metamotivo`` packages in its place: one whose networks are ours at the comparison sizes and
whose update checks what it reads of the replay, and one with other sizes."""

import importlib.util
import sys
import textwrap
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "pretrain_speed.py"

SAME_SIZES = """
import torch
from sb3_latent.bfm.fb import FBModel

class _Model:
    def __init__(self, obs_dim, action_dim, config):
        ours = FBModel(obs_dim, action_dim, config)
        self._forward_map, self._backward_map, self._actor = ours.forward_net, ours.backward_net, ours.actor

class FBAgent:
    updates = []

    def __init__(self, model, train, compile, cudagraphs):
        import sys
        sys.path.insert(0, {benchmarks!r})
        from pretrain_speed import comparison_config
        print("a line the benchmark must keep out of its output")
        self.batch_size = train["batch_size"]
        self._model = _Model(model["obs_dim"], model["action_dim"], comparison_config())

    def update(self, replay_buffer, step):
        batch = replay_buffer["train"].sample(self.batch_size)
        n = self.batch_size
        assert batch["observation"].shape == (n, 4) and batch["next"]["observation"].shape == (n, 4)
        assert batch["action"].shape == (n, 2)
        assert batch["next"]["terminated"].shape == (n, 1) and batch["next"]["terminated"].dtype == torch.bool
        FBAgent.updates.append(step)
"""

OTHER_SIZES = """
import torch

class _Model:
    def __init__(self):
        self._forward_map, self._backward_map, self._actor = torch.nn.Linear(4, 8), torch.nn.Linear(4, 8), torch.nn.Linear(4, 2)

class FBAgent:
    def __init__(self, **kwargs):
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
    for name in [name for name in sys.modules if name == "metamotivo" or name.startswith("metamotivo.")]:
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


def test_side_by_side_times_both_and_prints_the_ratio(pretrain_speed, tmp_path, capsys):
    root = fake_reference(tmp_path, SAME_SIZES.format(benchmarks=str(SCRIPT.parent)))
    pretrain_speed.compare_with_reference(root, seconds=0.05, repeats=2)
    out = capsys.readouterr().out
    agent_module = sys.modules["metamotivo.fb.agent"]
    # 5 warm-up updates, then at least one per window, with increasing step counts.
    assert len(agent_module.FBAgent.updates) >= 7 and agent_module.FBAgent.updates == sorted(set(agent_module.FBAgent.updates))
    assert "a line the benchmark must keep out of its output" not in out
    assert "| sb3_latent FBTrainer |" in out and f"| reference FBAgent ({root}) |" in out
    assert "ours / reference, median of the 2 pairs:" in out
