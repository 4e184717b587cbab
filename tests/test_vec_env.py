import gymnasium as gym
import numpy as np
import pytest
from dm_control.rl.control import PhysicsError

import sb3_latent  # noqa: F401
from sb3_latent.envs import DMCVectorEnv, env_id

ONE_TASK_PER_DOMAIN = [
    env_id("pointmass_maze", "fast_slow"),
    env_id("walker", "run"),
    env_id("cheetah", "walk"),
    env_id("quadruped", "stand"),
]


def _single_env_run(id, state, actions):
    env = gym.make(id).unwrapped
    first, _ = env.reset(options={"state": state})
    steps = [env.step(action) for action in actions]
    return first, np.array([s[0] for s in steps]), np.array([s[1] for s in steps])


@pytest.mark.parametrize("id", ONE_TASK_PER_DOMAIN)
def test_batched_env_matches_single_env(id):
    num_envs, steps = 3, 25
    envs = gym.make_vec(id, num_envs=num_envs)
    assert isinstance(envs, DMCVectorEnv)
    single = gym.make(id).unwrapped
    assert envs.single_observation_space == single.observation_space
    assert envs.single_action_space == single.action_space
    # Different start states per copy, taken from a random trajectory.
    single.reset(seed=0)
    states = []
    for _ in range(num_envs):
        for _ in range(5):
            single.step(single.action_space.sample())
        states.append(single.get_state())
    states = np.stack(states)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, *envs.action_space.shape)).astype(np.float32)
    first, _ = envs.reset(options={"state": states})
    np.testing.assert_array_equal(envs.get_state(), states)
    batch = [envs.step(action) for action in actions]
    for i in range(num_envs):
        expected_first, expected_obs, expected_rewards = _single_env_run(id, states[i], actions[:, i])
        np.testing.assert_array_equal(first[i], expected_first)
        np.testing.assert_array_equal(np.array([b[0][i] for b in batch]), expected_obs)
        np.testing.assert_array_equal(np.array([b[1][i] for b in batch]), expected_rewards)
    envs.close()


@pytest.mark.parametrize("id", [env_id("pointmass_maze", "loop"), env_id("cheetah", "run")])
def test_seeded_reset_matches_single_env(id):
    envs = gym.make_vec(id, num_envs=2)
    obs, _ = envs.reset(seed=7)
    for i in range(2):
        np.testing.assert_array_equal(obs[i], gym.make(id).unwrapped.reset(seed=7 + i)[0])
    again, _ = envs.reset(seed=7)
    np.testing.assert_array_equal(obs, again)


def test_autoreset_next_step():
    envs = gym.make_vec(env_id("pointmass_maze", "square"), num_envs=2, max_episode_steps=5)
    envs.reset(seed=0)
    actions = np.ones((2, 2), np.float32)
    for step in range(1, 6):
        _, _, terminated, truncated, _ = envs.step(actions)
        assert not terminated.any()
        assert truncated.all() == (step == 5) and truncated.any() == (step == 5)
    # The step after the end resets: first observation of a fresh start, reward 0.
    obs, rewards, terminated, truncated, _ = envs.step(actions)
    np.testing.assert_array_equal(rewards, 0.0)
    assert not truncated.any() and not terminated.any()
    np.testing.assert_array_equal(obs[:, 2:], 0.0)  # zero start velocity
    np.testing.assert_array_equal(envs.get_state()[:, 2:], 0.0)
    for _ in range(4):
        assert not envs.step(actions)[3].any()
    assert envs.step(actions)[3].all()


def test_default_episode_is_1000_steps():
    envs = gym.make_vec(env_id("pointmass_maze", "loop"), num_envs=2)
    envs.reset(seed=0)
    truncations = [envs.step(envs.action_space.sample())[3].all() for _ in range(1000)]
    assert truncations == [False] * 999 + [True]


def test_shape_errors():
    envs = gym.make_vec(env_id("walker", "stand"), num_envs=2)
    with pytest.raises(ValueError, match=r"\(2, 18\)"):
        envs.reset(options={"state": np.zeros((3, 18))})
    envs.reset(seed=0)
    with pytest.raises(ValueError, match=r"\(2, 6\)"):
        envs.step(np.zeros((2, 5), np.float32))
    with pytest.raises(ValueError, match="seeds"):
        envs.reset(seed=[1, 2, 3])


DIVERGING = [env_id("pointmass_maze", "reach_top_left"), env_id("walker", "walk"), env_id("quadruped", "walk")]


@pytest.mark.parametrize("id", DIVERGING)
def test_diverging_copy_raises_and_rolls_every_copy_back(id):
    envs = gym.make_vec(id, num_envs=3)
    reference = gym.make_vec(id, num_envs=3)
    envs.reset(seed=0)
    reference.reset(seed=0)
    actions = np.full(envs.action_space.shape, 0.3, dtype=np.float32)
    envs.step(actions)
    reference.step(actions)
    before, counts = envs.unwrapped.get_state(), envs.unwrapped._step_count.copy()
    envs.unwrapped.envs[1].physics.data.qvel[:] = 1e11  # a simulation that has diverged
    planted = envs.unwrapped.get_state()
    with pytest.raises(PhysicsError, match="copy 1"):
        envs.step(actions)
    np.testing.assert_array_equal(envs.unwrapped.get_state(), planted)  # nothing advanced, copy 1 as it was
    np.testing.assert_array_equal(envs.unwrapped._step_count, counts)
    envs.unwrapped.envs[1].physics.set_state(before[1])
    envs.unwrapped.envs[1].physics.forward()
    for _ in range(5):  # the rolled-back copies go on exactly as copies that never met the error
        obs, rewards, *_ = envs.step(actions)
        expected_obs, expected_rewards, *_ = reference.step(actions)
        np.testing.assert_array_equal(obs[[0, 2]], expected_obs[[0, 2]])
        np.testing.assert_array_equal(rewards[[0, 2]], expected_rewards[[0, 2]])


@pytest.mark.parametrize("id", [env_id("pointmass_maze", "reach_top_left"), env_id("walker", "walk")])
def test_single_env_rolls_back_a_diverging_step(id):
    env = gym.make(id).unwrapped
    env.reset(seed=0)
    env.physics.data.qvel[:] = 1e11
    planted = env.get_state()
    with pytest.raises(PhysicsError, match="BADQVEL"):
        env.step(np.zeros(env.action_space.shape))
    np.testing.assert_array_equal(env.get_state(), planted)


@pytest.mark.parametrize("value", [1e11, 1e39, np.inf])
def test_restore_refuses_a_diverged_state(value):
    env = gym.make(env_id("pointmass_maze", "reach_top_left"))
    env.reset(seed=0)
    state = env.unwrapped.get_state()
    state[3] = value
    with pytest.raises(ValueError, match=r"indices \[3\]"):
        env.reset(options={"state": state})
    envs = gym.make_vec(env_id("pointmass_maze", "reach_top_left"), num_envs=2)
    with pytest.raises(ValueError, match=r"indices \[3\]"):
        envs.reset(options={"state": np.stack([env.unwrapped.get_state(), state])})


@pytest.mark.parametrize("bad", [{"num_envs": 2.5}, {"num_envs": "2"}, {"num_envs": True}, {"num_envs": 0}])
def test_make_vec_refuses_a_bad_number_of_copies(bad):
    with pytest.raises(ValueError, match="num_envs"):
        gym.make_vec(env_id("walker", "walk"), **bad)


def test_vector_reset_takes_numpy_seeds_and_refuses_others():
    envs = gym.make_vec(env_id("walker", "walk"), num_envs=2)
    first, _ = envs.reset(seed=np.int64(3))
    again, _ = envs.reset(seed=3)
    np.testing.assert_array_equal(first, again)
    for bad in ("abc", 2.5, [1, "a"], [-1, 2]):
        with pytest.raises(ValueError, match="seed"):
            envs.reset(seed=bad)
