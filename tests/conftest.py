"""What the test modules share: the tiny FB model on pointmass (one builder), its saved
checkpoint, the algorithms on the shipped model, the scripts of benchmarks/ as modules, and the
tools' folders inside pytest's tmp."""

from __future__ import annotations

import importlib.util
import sys
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

import sb3_latent  # noqa: F401  (registers the envs)
from sb3_latent import LoLA, ReLA, ReLAa, TD3Init, TD3WarmStart, TD3WarmStartResidual, make_td3_z
from sb3_latent.bfm import FBConfig, FBModel, InferenceBuffer
from sb3_latent.bfm.pretrained import PRETRAINED_DIR

# Two cores are shared by the whole suite: one thread avoids oversubscription on tiny ops.
torch.set_num_threads(1)

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"
TASK = "sb3_latent/pointmass_maze-reach_top_left-v0"
LATENT = "sb3_latent/pointmass_maze-reach_top_left-latent-v0"
SMALL = dict(batch_size=32, seed=0)  # batch 256 by default; the critics keep their default widths
TINY_FB = FBConfig(z_dim=8, hidden_dim=32, embedding_dim=16, backward_hidden_dim=32)

#: name -> (constructor on the shipped model, env steps to learn, updates expected)
SHIPPED_ALGOS: dict[str, tuple[Callable[[], Any], int, int]] = {
    "lola": (lambda: LoLA("BFMPolicy", LATENT, seed=0), 5000, 2),
    "rela": (lambda: ReLA("BFMPolicy", TASK, **SMALL), 64, 64),
    "rela-a": (lambda: ReLAa("BFMPolicy", TASK, warm_start_steps=0, **SMALL), 64, 64),
    "td3-i": (lambda: TD3Init("BFMPolicy", TASK, **SMALL), 64, 64),
    "wsrl": (lambda: TD3WarmStart("BFMPolicy", TASK, warm_start_steps=32, **SMALL), 64, 32),
    "wsrl-r": (lambda: TD3WarmStartResidual("BFMPolicy", TASK, warm_start_steps=32, **SMALL), 64, 32),
    "td3-z": (lambda: make_td3_z(LATENT, learning_starts=0, **SMALL), 64, 64),
}


def tiny_fb(seed: int = 0, obs_dim: int = 4, start: str = "task") -> FBModel:
    """A tiny untrained FB model of pointmass with an inference buffer from short random rollouts
    (8 envs x 50 steps, from the task's start room, or from all over the maze with ``start="uniform"``);
    ``obs_dim`` other than 4 gives a model that does not fit the env (zero observations in its buffer)."""
    torch.manual_seed(seed)
    envs = gym.make_vec(TASK, num_envs=8, start=start)
    obs, _ = envs.reset(seed=seed)
    rng = np.random.default_rng(seed)
    rows: dict[str, list] = {name: [] for name in InferenceBuffer.field_names()}
    for _ in range(50):
        action = rng.uniform(-1, 1, size=(8, 2)).astype(np.float32)
        next_obs, *_ = envs.step(action)
        for name, value in zip(InferenceBuffer.field_names(), (obs, action, next_obs, envs.get_state()), strict=True):
            rows[name].append(value)
        obs = next_obs
    envs.close()
    model = FBModel(obs_dim, 2, TINY_FB, domain="pointmass_maze", preset="cpu")
    buffer = {name: np.concatenate(value) for name, value in rows.items()}
    if obs_dim != 4:
        for name in ("observation", "next_observation"):
            buffer[name] = np.zeros((len(buffer[name]), obs_dim), np.float32)
    model.set_inference_buffer(InferenceBuffer(**buffer))
    return model


@pytest.fixture(scope="session")
def make_tiny_fb() -> Callable[..., FBModel]:
    """:func:`tiny_fb`, the builder (called with its arguments in the tests)."""
    return tiny_fb


@pytest.fixture(scope="session")
def tiny_fb_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A checkpoint folder of ``tiny_fb()`` (read only: a test that writes makes its own)."""
    path = tmp_path_factory.mktemp("bfm") / "checkpoint"
    tiny_fb().save(path)
    return path


def benchmark_module(name: str) -> types.ModuleType:
    """The script ``benchmarks/<name>.py`` as a module, with its folder on ``sys.path`` (as when it runs: its imports
    of the other scripts) and registered in ``sys.modules`` (where dataclasses look their module up)."""
    if str(BENCHMARKS) not in sys.path:
        sys.path.insert(0, str(BENCHMARKS))
    spec = importlib.util.spec_from_file_location(f"{name}_benchmark", BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def load_benchmark() -> Callable[[str], types.ModuleType]:
    """:func:`benchmark_module`, the loader (called with the script's name in the tests)."""
    return benchmark_module


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    """A test taking ``algo_name`` runs once per algorithm of :data:`SHIPPED_ALGOS`."""
    if "algo_name" in metafunc.fixturenames:
        metafunc.parametrize("algo_name", list(SHIPPED_ALGOS))


@pytest.fixture
def shipped_algos(needs_shipped_model: None) -> dict[str, tuple[Callable[[], Any], int, int]]:
    """:data:`SHIPPED_ALGOS` (skipped without the shipped model)."""
    return SHIPPED_ALGOS


@pytest.fixture
def needs_shipped_model() -> None:
    """Skip where the shipped pointmass model is absent."""
    if not (PRETRAINED_DIR / "pointmass_maze_fb" / "config.json").is_file():
        pytest.skip("needs the shipped model")


@pytest.fixture(scope="session", autouse=True)
def tool_dirs_in_tmp(tmp_path_factory: pytest.TempPathFactory) -> None:
    """SB3 writes the logs of a model without ``tensorboard_log`` to ``SB3_LOGDIR``, else to a new
    ``SB3-<date>`` folder of the system temp dir, and torch.compile its kernels to
    ``TORCHINDUCTOR_CACHE_DIR``, else to ``<temp dir>/torchinductor_<user>``, and a local Ray its
    session files to ``RAY_TMPDIR``, else to ``/tmp/ray``: all three point inside pytest's tmp
    (subprocesses inherit them)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("SB3_LOGDIR", str(tmp_path_factory.mktemp("sb3_logs")))
        patch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path_factory.mktemp("torchinductor")))
        patch.setenv("RAY_TMPDIR", str(tmp_path_factory.mktemp("ray")))
        yield
