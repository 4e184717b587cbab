import gymnasium as gym
import numpy as np
import pytest

import sb3_latent  # noqa: F401
from sb3_latent.envs import all_env_ids, env_id, parse_env_id, relabel


def _good_pointmass_steps(id):
    """One-step transitions from states that score on loop, square and fast_slow (random play rarely does)."""
    env = gym.make(id).unwrapped
    # Clockwise on the diamond and in the square band; counter-clockwise in the fast_slow band.
    starts = [[-0.12, 0.12, 0.085, 0.085], [0.12, -0.12, -0.085, -0.085], [0.0, 0.25, 0.2, 0.0]]
    starts += [[0.0, 0.24, -0.047, 0.0], [0.24, 0.0, 0.0, 0.1], [-0.24, 0.0, 0.0, -0.1]]
    states, actions, rewards = [], [], []
    for start in starts:
        env.reset(options={"state": np.array(start)})
        action = np.clip(np.array(start[2:]) * 5, -1, 1).astype(np.float32)
        rewards.append(env.step(action)[1])
        states.append(env.get_state())
        actions.append(action)
    return np.array(states), np.array(actions), np.array(rewards)


def _online_trajectory(id, steps, seed, **kwargs):
    env = gym.make(id, **kwargs).unwrapped
    env.reset(seed=seed)
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, *env.action_space.shape)).astype(np.float32)
    states, rewards = [], []
    for action in actions:
        rewards.append(env.step(action)[1])
        states.append(env.get_state())
    return np.array(states), actions, np.array(rewards)


@pytest.mark.parametrize("id", all_env_ids())
def test_relabel_reproduces_online_rewards(id):
    if parse_env_id(id)[0] == "pointmass_maze":
        # Starts all over the maze, so that every task scores some of the states.
        runs = [_online_trajectory(id, 100, seed, start="uniform") for seed in range(6)]
        runs.append(_good_pointmass_steps(id))
        states, actions, rewards = (np.concatenate(parts) for parts in zip(*runs, strict=False))
    else:
        states, actions, rewards = _online_trajectory(id, 40, seed=0)
    relabelled = relabel(id, states, actions)
    assert relabelled.shape == rewards.shape
    np.testing.assert_allclose(relabelled, rewards, rtol=0, atol=1e-12)
    assert rewards.max() > 0  # the comparison is not vacuous


def test_relabel_with_another_task_of_the_domain():
    states, actions, _ = _online_trajectory(env_id("cheetah", "run"), 30, seed=1)
    env = gym.make(env_id("cheetah", "run_backward")).unwrapped
    expected = []
    for state in states:
        env.reset(options={"state": state})
        expected.append(env.task.get_reward(env.physics))
    np.testing.assert_allclose(relabel(env_id("cheetah", "run_backward"), states, actions), expected, atol=1e-12)


def test_relabel_shape_errors():
    id = env_id("walker", "walk")
    with pytest.raises(ValueError, match=r"\[N, 18\]"):
        relabel(id, np.zeros((3, 17)), np.zeros((3, 6)))
    with pytest.raises(ValueError, match=r"\[N, 18\]"):
        relabel(id, np.zeros(18), np.zeros((1, 6)))
    with pytest.raises(ValueError, match=r"\[3, 6\]"):
        relabel(id, np.zeros((3, 18)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"\[3, 2\]"):
        relabel(env_id("pointmass_maze", "loop"), np.zeros((3, 4)), np.zeros((2, 2)))


def test_relabel_unknown_id_lists_the_valid_ones():
    with pytest.raises(ValueError, match="sb3_latent/quadruped-jump-v0"):
        relabel("sb3_latent/humanoid-run-v0", np.zeros((1, 4)), np.zeros((1, 2)))


def test_pointmass_relabel_is_vectorised(monkeypatch):
    """Pointmass rewards come from one vectorised call: the per-state scoring path (set the
    state, ask the task) is never taken, and the rewards match the env's own."""
    rng = np.random.default_rng(0)
    states = np.concatenate([rng.uniform(-0.29, 0.29, (100_000, 2)), rng.uniform(-0.2, 0.2, (100_000, 2))], axis=1)
    actions = rng.uniform(-1, 1, (100_000, 2))
    id = env_id("pointmass_maze", "reach_bottom_right")
    task_class = type(gym.make(id).unwrapped.task)

    def per_state(*args, **kwargs):
        raise AssertionError("relabel scored a pointmass state one at a time")

    with monkeypatch.context() as patch:
        patch.setattr(task_class, "get_reward", per_state)
        rewards = relabel(id, states, actions)
    env = gym.make(id).unwrapped
    for i in range(0, 100_000, 25_000):
        env.reset(options={"state": states[i]})
        env.physics.set_control(actions[i])
        assert rewards[i] == env.task.get_reward(env.physics)
