"""HumEnv tasks: the env contract of the DMC envs (skipped where humenv is not installed)."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from sb3_latent.envs import env_id, humenv_env_ids, parse_env_id, relabel
from sb3_latent.envs import humenv as H

humenv = pytest.importorskip("humenv")
ID = env_id("humenv", "jump-2")


def _rollout(env, steps, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.uniform(-1, 1, size=69).astype(np.float32) for _ in range(steps)]


def test_ids_and_task_lists():
    assert H.STANDARD_TASKS == tuple(humenv.STANDARD_TASKS)
    assert sorted(H.TASKS) == sorted(humenv.ALL_TASKS) and len(H.TASKS) == 54
    for id in humenv_env_ids():
        assert id in gym.registry and id.replace("-v0", "-latent-v0") in gym.registry
    assert parse_env_id("sb3_latent/humenv-move-ego-0-2-raisearms-l-h-v0") == ("humenv", "move-ego-0-2-raisearms-l-h")
    assert gym.spec(ID).max_episode_steps == 300
    with pytest.raises(ValueError, match="humenv"):
        parse_env_id("sb3_latent/humenv-fly-v0")


def test_spaces_and_check_env():
    env = gym.make(ID)
    assert env.observation_space == gym.spaces.Box(-np.inf, np.inf, (358,), np.float32)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (69,), np.float32)
    check_env(env.unwrapped, skip_render_check=True)


def test_restore_reproduces_trajectory_bit_for_bit():
    env = gym.make(ID, state_init="Fall")
    env.reset(seed=3)
    actions = _rollout(env, 12)
    states, observations, rewards = [], [], []
    for action in actions:
        states.append(env.unwrapped.get_state())
        obs, reward, *_ = env.step(action)
        observations.append(obs)
        rewards.append(reward)
    env.reset(options={"state": states[4]})
    np.testing.assert_array_equal(env.unwrapped.get_state(), states[4])
    for t in range(4, 12):
        obs, reward, *_ = env.step(actions[t])
        np.testing.assert_array_equal(obs, observations[t])
        assert reward == rewards[t]
    with pytest.raises(ValueError, match="shape"):
        env.reset(options={"state": states[0][:-1]})


def test_start_state_options():
    default = gym.make(ID).reset(seed=0)[0]
    np.testing.assert_array_equal(default, gym.make(ID).reset(seed=1)[0])  # the T-pose
    fall = gym.make(ID, state_init="Fall").reset(seed=0)[0]
    assert not np.array_equal(default, fall)
    with pytest.raises(ValueError, match="state_init"):
        gym.make(ID, state_init="MoCap")


def test_batched_env_matches_single_env():
    envs = gym.make_vec(ID, num_envs=2, state_init="Fall")
    obs, _ = envs.reset(seed=5)
    singles = [gym.make(ID, state_init="Fall") for _ in range(2)]
    single_obs = [env.reset(seed=5 + i)[0] for i, env in enumerate(singles)]
    np.testing.assert_array_equal(obs, np.stack(single_obs))
    for action in _rollout(envs, 5):
        actions = np.stack([action, -action])
        obs, reward, *_ = envs.step(actions)
        for i, env in enumerate(singles):
            o, r, *_ = env.step(actions[i])
            np.testing.assert_array_equal(obs[i], o)
            assert reward[i] == r
    np.testing.assert_array_equal(envs.get_state(), np.stack([env.unwrapped.get_state() for env in singles]))
    states = envs.get_state()[::-1].copy()
    envs.reset(options={"state": states})
    np.testing.assert_array_equal(envs.get_state(), states)


def test_batched_autoreset_next_step():
    envs = gym.make_vec(ID, num_envs=2, max_episode_steps=3)
    envs.reset(seed=0)
    zeros = np.zeros((2, 69), dtype=np.float32)
    for _ in range(2):
        assert not envs.step(zeros)[3].any()
    assert envs.step(zeros)[3].all()
    obs, reward, _, truncated, _ = envs.step(zeros)
    assert not truncated.any() and (reward == 0).all()
    np.testing.assert_array_equal(obs[0], gym.make(ID).reset(seed=0)[0])


def test_relabel_equals_online_rewards():
    env = gym.make(env_id("humenv", "move-ego-0-2"), state_init="Fall")
    env.reset(seed=1)
    states, qpos_qvel, actions, rewards = [], [], [], []
    for action in _rollout(env, 10):
        rewards.append(env.step(action)[1])
        states.append(env.unwrapped.get_state())
        data = env.unwrapped.data
        qpos_qvel.append(np.concatenate([data.qpos, data.qvel]))
        actions.append(action)
    np.testing.assert_array_equal(relabel(env.spec.id, np.stack(states), np.stack(actions)), rewards)
    np.testing.assert_array_equal(relabel(env.spec.id, np.stack(qpos_qvel), np.stack(actions)), rewards)
    with pytest.raises(ValueError, match="physics_states"):
        relabel(env.spec.id, np.stack(states)[:, :10], np.stack(actions))


def test_envs_refuse_non_finite_and_non_real_actions_and_diverged_states():
    env, envs = gym.make(ID).unwrapped, gym.make_vec(ID, num_envs=2)
    env.reset(seed=0)
    envs.reset(seed=0)
    state, states = env.get_state(), envs.unwrapped.get_state()
    for entry in (np.nan, np.inf, "0.1", 1j):
        action = np.zeros(69, dtype=np.asarray(entry).dtype)
        action[5] = entry
        with pytest.raises(ValueError, match="action"):
            env.step(action)
        with pytest.raises(ValueError, match="action"):
            envs.step(np.stack([np.zeros(69), action]))
    for entry in (np.inf, 1e11):
        bad = state.copy()
        bad[-1] = entry
        with pytest.raises(ValueError, match="state"):
            env.reset(options={"state": bad})
        with pytest.raises(ValueError, match="state"):
            envs.reset(options={"state": np.stack([state, bad])})
    np.testing.assert_array_equal(env.get_state(), state)  # nothing was stepped or restored
    np.testing.assert_array_equal(envs.unwrapped.get_state(), states)
