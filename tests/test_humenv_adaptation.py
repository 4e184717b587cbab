"""LoLA, ReLA and TD3(I) on a HumEnv task with a tiny Meta Motivo-format model at HumEnv's
dimensions (random weights): a few updates, save/load, the BFM fingerprint check."""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import yaml

from sb3_latent import LoLA, ReLA, TD3Init
from sb3_latent.bfm import InferenceBuffer, load_bfm
from sb3_latent.bfm.metamotivo import random_metamotivo, s1_archi
from sb3_latent.envs import env_id
from sb3_latent.envs.humenv import TASKS
from sb3_latent.zoo import LATENT_ACTION_ALGOS, ZOO_HYPERPARAMS_DIR

pytest.importorskip("humenv")
TASK_ID = env_id("humenv", "move-ego-0-2")
LATENT_ID = env_id("humenv", "move-ego-0-2").replace("-v0", "-latent-v0")
TINY = s1_archi(z_dim=8, hidden_dim=32, backward_hidden_dim=16, discriminator_hidden_dim=16)
# Until ReLA's replay cache has a fallback for BFMs without its state-only parts.
NO_PARTS_CACHE = {"cache_next_state_parts": False}


def _buffer(steps: int = 40) -> InferenceBuffer:
    env = gym.make(TASK_ID, state_init="Fall")
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    rows = {"observation": [], "action": [], "next_observation": [], "next_physics": []}
    for _ in range(steps):
        action = rng.uniform(-1, 1, size=69).astype(np.float32)
        next_obs, *_ = env.step(action)
        for name, value in zip(rows, (obs, action, next_obs, env.unwrapped.get_state()), strict=False):
            rows[name].append(value)
        obs = next_obs
    return InferenceBuffer(**{name: np.stack(value) for name, value in rows.items()})


@pytest.fixture(scope="module")
def bfm_folder(tmp_path_factory):
    model = random_metamotivo(358, 69, TINY, seed=0)
    model.set_inference_buffer(_buffer())
    folder = tmp_path_factory.mktemp("mm") / "tiny_metamotivo"
    model.save(folder)
    return folder


def test_lola_learns_saves_and_checks_the_bfm(bfm_folder, tmp_path):
    env = gym.make(LATENT_ID, bfm=str(bfm_folder))
    model = LoLA("BFMPolicy", env, n_trajectories=4, n_latents_per_state=2, lookahead_horizon=5, seed=0)
    mu0 = model.policy.mu.detach().clone()
    model.learn(60)
    assert model.num_timesteps >= 60 and not np.allclose(model.policy.mu.detach(), mu0)
    model.save(tmp_path / "lola")
    loaded = LoLA.load(tmp_path / "lola", env=gym.make(LATENT_ID, bfm=str(bfm_folder)))
    np.testing.assert_array_equal(loaded.policy.mu.detach(), model.policy.mu.detach())
    other = random_metamotivo(358, 69, TINY, seed=1)
    other.set_inference_buffer(load_bfm(bfm_folder).inference_buffer)
    with pytest.raises(ValueError, match="fingerprint"):
        LoLA.load(tmp_path / "lola", env=gym.make(LATENT_ID, bfm=other))


def test_rela_learns_and_saves(bfm_folder, tmp_path):
    model = ReLA(
        "BFMPolicy",
        TASK_ID,
        bfm=str(bfm_folder),
        batch_size=16,
        warm_start_steps=20,
        seed=0,
        replay_buffer_kwargs=NO_PARTS_CACHE,
    )
    z0 = model.z
    model.learn(40)
    assert not np.allclose(model.z, z0) and np.isclose(np.linalg.norm(model.z), np.sqrt(8), atol=1e-5)
    model.save(tmp_path / "rela")
    loaded = ReLA.load(tmp_path / "rela", env=TASK_ID)
    np.testing.assert_array_equal(loaded.z, model.z)
    obs = gym.make(TASK_ID).reset(seed=0)[0]
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


def test_td3_init_copies_the_meta_motivo_actor_and_learns(bfm_folder, tmp_path):
    bfm = load_bfm(bfm_folder)
    model = TD3Init(
        "BFMPolicy",
        TASK_ID,
        bfm=str(bfm_folder),
        batch_size=16,
        warm_start_steps=20,
        seed=0,
        policy_kwargs={"net_arch": [32, 32]},
    )
    obs = gym.make(TASK_ID).reset(seed=0)[0]
    z_r = model.policy.z_r
    np.testing.assert_allclose(model.predict(obs, deterministic=True)[0], bfm.act(obs[None], z_r)[0].numpy(), atol=1e-6)
    model.learn(40)
    model.save(tmp_path / "td3i")
    loaded = TD3Init.load(tmp_path / "td3i", env=TASK_ID)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


def _zoo(*args: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sb3_latent.train", *args], cwd=cwd, capture_output=True, text=True, timeout=600
    )


@pytest.mark.parametrize("algo", ["lola", "rela", "td3_init"])
def test_zoo_yaml_has_every_humenv_id(algo):
    entries = yaml.safe_load((ZOO_HYPERPARAMS_DIR / f"{algo}.yml").read_text())
    suffix = "-latent-v0" if algo in LATENT_ACTION_ALGOS else "-v0"
    for task in TASKS:
        assert entries[f"sb3_latent/humenv-{task}{suffix}"]["n_timesteps"] == 6000  # 20 episodes of 300 steps


@pytest.mark.slow
def test_lola_and_rela_through_the_zoo(bfm_folder, tmp_path):
    result = _zoo(
        "--algo",
        "lola",
        "--env",
        LATENT_ID,
        "-n",
        "40",
        "--eval-freq",
        "-1",
        "-f",
        "logs",
        "--env-kwargs",
        f"bfm:'{bfm_folder}'",
        "-params",
        "n_trajectories:4",
        "n_latents_per_state:2",
        "lookahead_horizon:5",
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert (tmp_path / "logs" / "lola" / f"{LATENT_ID.replace('/', '-')}_1" / f"{LATENT_ID.replace('/', '-')}.zip").is_file()
    result = _zoo(
        "--algo",
        "rela",
        "--env",
        TASK_ID,
        "-n",
        "30",
        "--eval-freq",
        "-1",
        "-f",
        "logs",
        "-params",
        f"bfm:'{bfm_folder}'",
        "batch_size:16",
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert (tmp_path / "logs" / "rela" / f"{TASK_ID.replace('/', '-')}_1" / f"{TASK_ID.replace('/', '-')}.zip").is_file()
