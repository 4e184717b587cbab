"""Tasks from a user's reward (register_task, combine) on the four DMC domains: the contracts of the built-in tasks."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from dm_control.utils.rewards import tolerance

import sb3_latent  # noqa: F401
from sb3_latent import BFMLatentEnv, LoLA, ReLA, TD3Init
from sb3_latent.bfm import FBConfig, FBModel, InferenceBuffer
from sb3_latent.envs import combine, env_id, register_task, relabel
from sb3_latent.latent_env import latent_env_id

ROOT = Path(__file__).resolve().parent.parent
DOMAINS = ("pointmass_maze", "walker", "cheetah", "quadruped")
GAP = np.array([-0.24, 0.0])  # the centre of the gap between the two left rooms


# User-written rewards: each reads the physics the way a user would (body poses, sensors, named joints, the action).
def pointmass_gap(physics, action):
    distance = np.linalg.norm(physics.named.data.geom_xpos["pointmass"][:2] - GAP)
    return tolerance(distance, bounds=(0, 0.02), margin=0.2) * (1 - 0.1 * np.mean(action**2))


def pointmass_gap_batched(states, actions):
    distance = np.linalg.norm(states[:, :2] - GAP, axis=1)
    return tolerance(distance, bounds=(0, 0.02), margin=0.2) * (1 - 0.1 * np.mean(actions**2, axis=1))


def walker_backward(physics, action):
    standing = tolerance(physics.named.data.qpos["rootz"] + 1.3, bounds=(1.2, float("inf")), margin=0.6)
    backward = tolerance(-physics.horizontal_velocity(), bounds=(1, float("inf")), margin=1, value_at_margin=0.5)
    return standing * (1 + backward) / 2 + 0.01 * physics.torso_height()


def cheetah_speed_5(physics, action):
    return tolerance(physics.speed(), bounds=(5, 5), margin=5, value_at_margin=0, sigmoid="linear") - 0.01 * np.sum(action**2)


def quadruped_turn(physics, action):
    yaw_rate = physics.named.data.sensordata["imu_gyro"][2]
    upright = (1 + physics.torso_upright()) / 2
    turn = tolerance(yaw_rate, bounds=(1, float("inf")), margin=1, value_at_margin=0, sigmoid="linear")
    return upright * turn + 0.1 * upright


REWARDS = {"pointmass_maze": pointmass_gap, "walker": walker_backward, "cheetah": cheetah_speed_5, "quadruped": quadruped_turn}
NAME = "test_custom"


@pytest.fixture(scope="module", autouse=True)
def registered():
    for domain, reward in REWARDS.items():
        register_task(domain, NAME, reward)
    register_task("pointmass_maze", "test_custom_batched", pointmass_gap, pointmass_gap_batched)


def trajectory(id: str, steps: int, seed: int = 0, **kwargs):
    """Observations, physics states, rewards of random play from ``reset(seed=seed)``, and the actions."""
    env = gym.make(id, **kwargs).unwrapped
    obs, _ = env.reset(seed=seed)
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, *env.action_space.shape)).astype(np.float32)
    observations, states, rewards = [obs], [], []
    for action in actions:
        obs, reward, *_ = env.step(action)
        observations.append(obs)
        states.append(env.get_state())
        rewards.append(reward)
    return np.array(observations), np.array(states), np.array(rewards), actions


@pytest.mark.parametrize("domain", DOMAINS)
def test_restore_and_make_vec_reproduce_the_single_env(domain):
    id = env_id(domain, NAME)
    observations, states, rewards, actions = trajectory(id, 30)
    assert np.ptp(rewards) > 0  # the reward depends on the state: the comparisons are not vacuous
    env = gym.make(id).unwrapped
    env.reset(options={"state": states[9]})
    replay = [env.step(action) for action in actions[10:]]
    np.testing.assert_array_equal([step[1] for step in replay], rewards[10:])
    np.testing.assert_array_equal([step[0] for step in replay], observations[11:])
    envs = gym.make_vec(id, num_envs=2)
    obs, _ = envs.reset(seed=0)
    np.testing.assert_array_equal(obs[0], observations[0])
    batched = [envs.step(np.stack([action, action]))[1][0] for action in actions]
    envs.close()
    np.testing.assert_array_equal(batched, rewards)


@pytest.mark.parametrize("domain", DOMAINS)
def test_relabel_equals_the_online_rewards(domain):
    id = env_id(domain, NAME)
    kwargs = {"start": "uniform"} if domain == "pointmass_maze" else {}
    _, states, rewards, actions = trajectory(id, 40, **kwargs)
    np.testing.assert_allclose(relabel(id, states, actions), rewards, rtol=0, atol=1e-12)
    if domain == "pointmass_maze":
        batched_id = env_id(domain, "test_custom_batched")
        np.testing.assert_allclose(relabel(batched_id, states, actions), rewards, rtol=0, atol=1e-12)


def small_fb(domain: str, seed: int = 0) -> FBModel:
    """A tiny untrained FB model of ``domain`` with an inference buffer from 100 random steps."""
    torch.manual_seed(seed)
    envs = gym.make_vec(env_id(domain, NAME), num_envs=4)
    obs, _ = envs.reset(seed=seed)
    rng = np.random.default_rng(seed)
    rows = {name: [] for name in InferenceBuffer.field_names()}
    for _ in range(25):
        action = rng.uniform(-1, 1, size=envs.action_space.shape).astype(np.float32)
        next_obs, *_ = envs.step(action)
        for name, value in zip(InferenceBuffer.field_names(), (obs, action, next_obs, envs.get_state()), strict=False):
            rows[name].append(value)
        obs = next_obs
    envs.close()
    obs_dim, action_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    config = FBConfig(z_dim=8, hidden_dim=32, embedding_dim=16, backward_hidden_dim=32)
    model = FBModel(obs_dim, action_dim, config, domain=domain, preset="cpu")
    model.set_inference_buffer(InferenceBuffer(**{name: np.concatenate(value) for name, value in rows.items()}))
    return model.eval().requires_grad_(False)


@pytest.mark.parametrize("domain", DOMAINS)
def test_zero_shot_lola_rela_and_a_baseline_take_the_task(domain):
    bfm = small_fb(domain)
    env = gym.make(latent_env_id(domain, NAME), bfm=bfm).unwrapped
    assert isinstance(env, BFMLatentEnv)
    # z_r regresses the user's reward, scored on each state of the inference buffer, on the features.
    buffer = bfm.inference_buffer
    physics = gym.make(env_id(domain, NAME)).unwrapped.physics
    expected = []
    for state, action in zip(buffer.next_physics, buffer.action, strict=False):
        with physics.reset_context():
            physics.set_state(state)
            physics.set_control(action)
        expected.append(REWARDS[domain](physics, action.astype(np.float64)))
    w_r = bfm.reward_weights(buffer.next_observation, np.array(expected, dtype=np.float32)).numpy()
    np.testing.assert_allclose(env.w_r, w_r, rtol=1e-5, atol=1e-6)

    lola = LoLA("BFMPolicy", env, n_trajectories=2, n_latents_per_state=2, lookahead_horizon=10, seed=0)
    lola.learn(40)
    assert lola.num_timesteps >= 40
    rela = ReLA("BFMPolicy", env_id(domain, NAME), bfm=bfm, batch_size=16, seed=0)
    rela.learn(30)
    assert rela.num_timesteps == 30 and rela._n_updates > 0
    td3 = TD3Init("BFMPolicy", env_id(domain, NAME), bfm=bfm, batch_size=16, policy_kwargs={"net_arch": [32, 32]}, seed=0)
    td3.learn(30)
    assert td3.num_timesteps == 30


def test_combine_sums_and_multiplies_existing_tasks():
    _, states, _, actions = trajectory(env_id("walker", "stand"), 30)
    stand, run = (relabel(env_id("walker", task), states, actions) for task in ("stand", "run"))
    mine = relabel(env_id("walker", NAME), states, actions)
    id = combine("walker", "test_stand_run_mine", ["stand", "run", NAME], weights=[0.5, 2.0, 1.0])
    np.testing.assert_allclose(relabel(id, states, actions), 0.5 * stand + 2 * run + mine, rtol=1e-12)
    id = combine("walker", "test_stand_times_run", ["stand", "run"], mode="product")
    np.testing.assert_allclose(relabel(id, states, actions), stand * run, rtol=1e-12)
    # Online as relabelled.
    _, states, rewards, actions = trajectory(id, 20)
    np.testing.assert_allclose(relabel(id, states, actions), rewards, rtol=0, atol=1e-12)

    # Pointmass tasks have batched rewards: so has their combination, and it scores as the env does.
    id = combine("pointmass_maze", "test_gap_or_top_left", ["test_custom_batched", "reach_top_left"], weights=[1.0, 0.5])
    _, states, rewards, actions = trajectory(id, 50, start="uniform")
    np.testing.assert_allclose(relabel(id, states, actions), rewards, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="not tasks of walker"):
        combine("walker", "test_bad", ["stand", "swim"])
    with pytest.raises(ValueError, match="weights"):
        combine("walker", "test_bad", ["stand", "run"], weights=[1.0])


def _late_or_right(physics) -> bool:
    """After 0.05 s (from step 3 on), or right of x = 0.05 (the relabelled states below; the start room is left)."""
    return physics.data.time > 0.05 or physics.data.qpos[0] > 0.05


@pytest.mark.parametrize(
    "reward, error, word",
    [
        (lambda physics, action: 1 / 0 if _late_or_right(physics) else 0.0, RuntimeError, "ZeroDivisionError"),
        (lambda physics, action: None, TypeError, "real number"),
        (lambda physics, action: np.ones(2), TypeError, "real number"),
        (lambda physics, action: float("nan") if _late_or_right(physics) else 0.0, ValueError, "finite"),
    ],
    ids=["raises", "none", "array", "nan"],
)
def test_a_bad_reward_stops_with_the_task_and_the_step(reward, error, word):
    id = register_task("pointmass_maze", "test_bad_reward", reward)
    env = gym.make(id)
    env.reset(seed=0)
    with pytest.raises(error, match=word) as info:
        for _ in range(10):
            env.step(env.action_space.sample())
    assert "pointmass_maze-test_bad_reward" in str(info.value) and "step" in str(info.value)
    if word in ("ZeroDivisionError", "finite"):
        # Control timestep 0.02 s: the first step past 0.05 s is step 3.
        assert "step 3 " in str(info.value)
    states = np.tile([[0.1, 0.1, 0.0, 0.0]], (5, 1))
    with pytest.raises(error, match=word) as info:
        relabel(id, states, np.zeros((5, 2)))
    assert "row 0 " in str(info.value)


def test_a_bad_batched_reward_is_refused():
    states, actions = np.random.default_rng(0).uniform(-0.2, 0.2, (20, 4)), np.zeros((20, 2))
    id = register_task("pointmass_maze", "test_bad_batched", pointmass_gap, lambda s, a: pointmass_gap_batched(s, a) + 0.1)
    with pytest.raises(ValueError, match="agree"):
        relabel(id, states, actions)
    register_task("pointmass_maze", "test_bad_batched", pointmass_gap, lambda s, a: np.zeros(3))
    with pytest.raises(TypeError, match="shape"):
        relabel(id, states, actions)
    nan_in_row_4 = lambda s, a: np.where(np.arange(len(s)) == 4, np.nan, 0.0)  # noqa: E731
    register_task("pointmass_maze", "test_bad_batched", pointmass_gap, nan_in_row_4)
    with pytest.raises(ValueError, match="row 4"):
        relabel(id, states, actions)


def test_names_that_clash_or_do_not_fit_an_id_are_refused():
    with pytest.raises(ValueError, match="built-in"):
        register_task("walker", "run", walker_backward)
    with pytest.raises(ValueError, match="underscores"):
        register_task("walker", "my-task", walker_backward)
    with pytest.raises(ValueError, match="domain"):
        register_task("humanoid", "my_task", walker_backward)
    with pytest.raises(TypeError, match="reward"):
        register_task("walker", "my_task", 1.0)


def test_registering_again_replaces_the_reward():
    id = register_task("cheetah", "test_replaced", lambda physics, action: 1.0)
    _, states, _, actions = trajectory(env_id("cheetah", "run"), 5)
    assert (relabel(id, states, actions) == 1.0).all()
    register_task("cheetah", "test_replaced", lambda physics, action: 2.0)
    assert (relabel(id, states, actions) == 2.0).all()
    env = gym.make(id)
    env.reset(seed=0)
    assert env.step(env.action_space.sample())[1] == 2.0


USER_MODULE = """
import numpy as np
from dm_control.utils.rewards import tolerance

from sb3_latent.envs import register_task


def reach_gap(physics, action):
    distance = np.linalg.norm(physics.named.data.geom_xpos["pointmass"][:2] - np.array([-0.24, 0.0]))
    return tolerance(distance, bounds=(0, 0.02), margin=0.2)


register_task("pointmass_maze", "cli_gap", reach_gap)
"""


@pytest.fixture
def user_module(tmp_path):
    """A user's module registering a pointmass task, a BFM folder beside it, and the environment that finds both."""
    (tmp_path / "my_rewards.py").write_text(textwrap.dedent(USER_MODULE))
    small_fb("pointmass_maze").save(tmp_path / "bfm")
    return {**os.environ, "PYTHONPATH": f"{tmp_path}:{ROOT}"}


def run(*args: str, cwd: Path, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_the_zoo_cli_imports_the_user_module(user_module, tmp_path):
    latent = "sb3_latent/pointmass_maze-cli_gap-latent-v0"
    train = [
        "-m",
        "sb3_latent.train",
        "--algo",
        "lola",
        "--env",
        latent,
        "-n",
        "40",
        "--eval-freq",
        "-1",
        "-f",
        "logs",
        "--env-kwargs",
        f"bfm:'{tmp_path / 'bfm'}'",
        "-params",
        "n_trajectories:2",
        "n_latents_per_state:2",
        "lookahead_horizon:10",
    ]
    result = run(*train, cwd=tmp_path, env=user_module)
    assert result.returncode != 0 and "not found in gym registry" in result.stderr  # without the module
    result = run(*train, "--gym-packages", "my_rewards", cwd=tmp_path, env=user_module)
    assert result.returncode == 0, result.stderr[-3000:]
    assert (tmp_path / "logs" / "lola" / f"{latent.replace('/', '-')}_1" / f"{latent.replace('/', '-')}.zip").is_file()


def test_a_grid_run_imports_the_user_module_first(tmp_path, monkeypatch):
    """What a Ray worker of benchmarks/adaptation.py runs: the task exists only once the module is imported."""
    (tmp_path / "my_grid_rewards.py").write_text(textwrap.dedent(USER_MODULE.replace("cli_gap", "grid_gap")))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    import adaptation

    class Built(Exception):
        pass

    def build_model(spec):
        BFMLatentEnv(spec.task, bfm=small_fb("pointmass_maze"))
        raise Built  # the run itself is the Ray test's

    monkeypatch.setattr(adaptation, "build_model", build_model)
    spec = adaptation.RunSpec(
        bfm="unused",
        task="sb3_latent/pointmass_maze-grid_gap-v0",
        algo="lola",
        seed=0,
        episodes=1,
        eval_every=1,
        eval_episodes=2,
    )
    with pytest.raises(ValueError, match="grid_gap"):
        adaptation.run_one(spec)
    with pytest.raises(Built):
        adaptation.run_one(spec, gym_packages=("my_grid_rewards",))


@pytest.mark.slow
def test_the_ray_grid_workers_import_the_user_module(user_module, tmp_path):
    """The driver's import alone would not register the task in the Ray workers."""
    out = tmp_path / "grid"
    grid = [
        "--gym-packages",
        "my_rewards",
        "--bfm",
        str(tmp_path / "bfm"),
        "--algos",
        "lola",
        "--tasks",
        "cli_gap",
        "--seeds",
        "1",
        "--episodes",
        "1",
        "--eval-every",
        "1",
        "--eval-episodes",
        "2",
        "--set",
        "lookahead_horizon=10",
    ]
    result = run(str(ROOT / "benchmarks" / "adaptation.py"), *grid, "--out", str(out), "--ray", cwd=tmp_path, env=user_module)
    assert result.returncode == 0, result.stderr[-3000:]
    rows = (out / "runs.csv").read_text().splitlines()
    assert len(rows) == 3 and all("cli_gap" in row for row in rows[1:])


@pytest.mark.parametrize("domain", DOMAINS)
def test_the_example_rewards_of_the_benchmark_score_as_the_env_does(domain, monkeypatch):
    import importlib

    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    examples = importlib.import_module("custom_rewards")
    id = env_id(domain, examples.TASKS[domain][0])
    _, states, rewards, actions = trajectory(id, 30, **({"start": "uniform"} if domain == "pointmass_maze" else {}))
    np.testing.assert_allclose(relabel(id, states, actions), rewards, rtol=0, atol=1e-12)
    assert np.isfinite(rewards).all() and (rewards >= 0).all() and (rewards <= 1).all()
