import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sb3_latent  # noqa: F401
from sb3_latent.envs import EPISODE_STEPS, TASKS, all_env_ids, env_id, make_physics_env, parse_env_id, pointmass

ONE_TASK_PER_DOMAIN = [
    env_id("pointmass_maze", "loop"),
    env_id("walker", "flip"),
    env_id("cheetah", "walk_backward"),
    env_id("quadruped", "jump"),
]
SIZES = {"pointmass_maze": (4, 2, 4), "walker": (24, 6, 18), "cheetah": (17, 6, 18), "quadruped": (78, 12, 57)}


def test_ids():
    assert sum(len(tasks) for tasks in TASKS.values()) == 19
    assert len(set(all_env_ids())) == 19
    for domain, tasks in TASKS.items():
        for task in tasks:
            assert parse_env_id(env_id(domain, task)) == (domain, task)
            assert env_id(domain, task) in gym.registry
    with pytest.raises(ValueError, match="sb3_latent/walker-flip-v0"):
        parse_env_id("sb3_latent/walker-backflip-v0")
    with pytest.raises(ValueError, match="walker"):
        env_id("walkr", "stand")


@pytest.mark.parametrize("id", all_env_ids())
def test_check_env(id):
    env = gym.make(id)
    check_env(env.unwrapped, skip_render_check=True)
    domain, _ = parse_env_id(id)
    obs_size, action_dim, state_size = SIZES[domain]
    assert env.observation_space == gym.spaces.Box(-np.inf, np.inf, (obs_size,), np.float32)
    assert env.action_space == gym.spaces.Box(-1, 1, (action_dim,), np.float32)
    assert env.unwrapped.get_state().shape == (state_size,)
    assert env.unwrapped.get_state().dtype == np.float64


@pytest.mark.parametrize("id", ONE_TASK_PER_DOMAIN)
def test_episode_truncates_at_1000_and_restore_starts_a_new_episode(id):
    env = gym.make(id).unwrapped
    env.reset(seed=0)
    for step in range(1, EPISODE_STEPS + 1):
        _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        assert isinstance(reward, float) and not terminated
        assert truncated == (step == EPISODE_STEPS)
        if step == 10:
            state = env.get_state()
    env.reset(options={"state": state})
    truncations = [env.step(np.zeros(env.action_space.shape, np.float32))[3] for _ in range(EPISODE_STEPS)]
    assert truncations == [False] * (EPISODE_STEPS - 1) + [True]


def test_gym_make_time_limit_agrees():
    env = gym.make(env_id("pointmass_maze", "square"))
    env.reset(seed=0)
    for _ in range(EPISODE_STEPS - 1):
        assert not env.step(env.action_space.sample())[3]
    assert env.step(env.action_space.sample())[3]


@pytest.mark.parametrize("id", ONE_TASK_PER_DOMAIN)
def test_restore_reproduces_trajectory_bit_for_bit(id):
    env = gym.make(id).unwrapped
    env.reset(seed=1)
    actions = np.random.default_rng(0).uniform(-1, 1, (40, *env.action_space.shape)).astype(np.float32)
    states, observations, rewards = [], [], []
    for action in actions:
        obs, reward, *_ = env.step(action)
        states.append(env.get_state())
        observations.append(obs)
        rewards.append(reward)
    for start in (0, 17):
        env.reset(options={"state": states[start]})
        np.testing.assert_array_equal(env.get_state(), states[start])
        for t in range(start + 1, len(actions)):
            obs, reward, *_ = env.step(actions[t])
            np.testing.assert_array_equal(obs, observations[t])
            assert reward == rewards[t]
            np.testing.assert_array_equal(env.get_state(), states[t])


def test_restore_wrong_size():
    env = gym.make(env_id("walker", "stand")).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"\(18,\).*\(17,\)"):
        env.reset(options={"state": np.zeros(17)})


@pytest.mark.parametrize("id", ONE_TASK_PER_DOMAIN)
def test_seeded_reset_is_reproducible_and_leaves_global_numpy_alone(id):
    env = gym.make(id).unwrapped
    global_state = np.random.get_state()[1].copy()
    first, _ = env.reset(seed=5)
    second, _ = env.reset(seed=5)
    other, _ = env.reset(seed=6)
    env.step(env.action_space.sample())
    np.testing.assert_array_equal(first, second)
    assert not np.array_equal(first, other)
    np.testing.assert_array_equal(np.random.get_state()[1], global_state)


def test_physics_and_task_are_exposed():
    env = gym.make(env_id("cheetah", "run")).unwrapped
    env.reset(seed=0)
    _, reward, *_ = env.step(env.action_space.sample())
    assert env.task.get_reward(env.physics) == reward


_RENDER_SCRIPT = """
import gymnasium as gym, sb3_latent
env = gym.make("sb3_latent/pointmass_maze-loop-v0", render_mode="rgb_array", render_kwargs={"width": 32, "height": 24})
env.reset(seed=0)
frame = env.render()
assert frame.shape == (24, 32, 3) and frame.dtype.name == "uint8" and frame.std() > 0, frame.shape
print("rendered")
"""


def test_render_rgb_array():
    import os
    import subprocess
    import sys

    # A fresh interpreter: MuJoCo picks its GL backend at import, headless machines need egl.
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    result = subprocess.run([sys.executable, "-c", _RENDER_SCRIPT], env=env, capture_output=True, text=True, timeout=120)
    if result.returncode != 0 and "AssertionError" not in result.stderr:
        pytest.skip(f"no MuJoCo GL backend: {result.stderr.strip().splitlines()[-1]}")
    assert "rendered" in result.stdout, result.stderr


def test_unknown_render_mode_and_kwargs():
    with pytest.raises(ValueError, match="render_mode"):
        gym.make(env_id("walker", "run"), render_mode="human")
    with pytest.raises(TypeError, match="reach_margin"):
        make_physics_env("walker", "run", reach_margin=0.1)


# --- pointmass maze ---------------------------------------------------------------------------


def test_maze_model_matches_constants():
    physics = make_physics_env("pointmass_maze", "loop").physics
    model = physics.named.model
    assert physics.model.opt.timestep == pointmass.CONTROL_TIMESTEP
    np.testing.assert_allclose(model.jnt_range["root_x"], [-pointmass.JOINT_LIMIT, pointmass.JOINT_LIMIT])
    np.testing.assert_allclose(model.dof_damping, [1, 1])
    np.testing.assert_allclose(model.actuator_gear[:, 0], [0.1, 0.1])
    assert model.body_mass["pointmass"] == pytest.approx(0.3)
    assert model.geom_size["pointmass"][0] == pointmass.AGENT_RADIUS
    half = [pointmass.WALL_HALF_LENGTH, pointmass.WALL_HALF_THICKNESS]
    np.testing.assert_allclose(model.geom_size["maze_horizontal"][:2], half)
    np.testing.assert_allclose(model.geom_size["maze_vertical"][:2], half[::-1])


def test_walls_block_the_agent():
    env = gym.make(env_id("pointmass_maze", "loop")).unwrapped
    # Just below the horizontal wall in the top-left room, pushing down.
    env.reset(options={"state": np.array([-0.1, 0.06, 0.0, 0.0])})
    for _ in range(100):
        obs, *_ = env.step(np.array([0.0, -1.0], np.float32))
    assert obs[1] > pointmass.WALL_HALF_THICKNESS
    # Outer wall at the joint limit.
    env.reset(options={"state": np.array([0.2, 0.2, 0.0, 0.0])})
    for _ in range(200):
        obs, *_ = env.step(np.array([1.0, 0.0], np.float32))
    assert obs[0] <= pointmass.JOINT_LIMIT + 1e-3


def test_room_of_and_starts():
    xy = np.array([[-0.1, 0.1], [0.1, 0.1], [-0.1, -0.1], [0.1, -0.1]])
    np.testing.assert_array_equal(pointmass.room_of(xy), [0, 1, 2, 3])
    np.testing.assert_array_equal(pointmass.room_of(pointmass.ROOM_CENTERS), [0, 1, 2, 3])
    random = np.random.RandomState(0)
    task_starts = np.array([pointmass.sample_start(random, "task") for _ in range(200)])
    assert np.all(task_starts >= pointmass.TASK_START_LOW) and np.all(task_starts <= pointmass.TASK_START_HIGH)
    uniform = np.array([pointmass.sample_start(random, "uniform") for _ in range(400)])
    assert pointmass.in_free_space(uniform).all()
    assert set(pointmass.room_of(uniform)) == {0, 1, 2, 3}
    assert not pointmass.in_free_space(np.array([0.1, 0.0]))
    env = gym.make(env_id("pointmass_maze", "loop"), start="uniform").unwrapped
    assert {pointmass.room_of(env.reset(seed=s)[0][:2]).item() for s in range(40)} == {0, 1, 2, 3}
    with pytest.raises(ValueError, match="uniform"):
        make_physics_env("pointmass_maze", "loop", start="anywhere")


def _score(task, position, velocity, control=None, **kwargs):
    position, velocity = np.atleast_2d(position), np.atleast_2d(velocity)
    control = np.zeros_like(position) if control is None else np.atleast_2d(control)
    return pointmass.batch_reward(task, **kwargs)(position, velocity, control)


@pytest.mark.parametrize("room", range(4))
def test_reach_rewards(room):
    task = "reach_" + pointmass.ROOM_NAMES[room]
    target = pointmass.ROOM_CENTERS[room]
    zero = np.zeros(2)
    assert _score(task, target, zero)[0] == 1.0
    assert _score(task, target + [0.01, 0.0], zero)[0] == 1.0  # inside the target radius
    assert _score(task, target + [0.015 + 0.09, 0.0], zero)[0] == pytest.approx(0.1)  # at the margin
    assert _score(task, -target, zero)[0] < 1e-6  # the opposite room
    # Full control costs a fifth of the reward.
    assert _score(task, target, zero, control=[1.0, 1.0])[0] == pytest.approx(0.8)
    # The older sparse variant.
    assert _score(task, target + [0.03, 0.0], zero, reach_margin=0.015)[0] == pytest.approx(0.1)


def _diamond(clockwise: bool, speed: float = 0.08, n: int = 200):
    """Points on |x| + |y| = 0.24 (quadrant interiors) with the velocity of the side, per component."""
    angle = np.linspace(0, 2 * np.pi, n, endpoint=False) + 0.1
    direction = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    position = 0.24 * direction / np.abs(direction).sum(axis=1, keepdims=True)
    # Clockwise: at the top moving right, on the right moving down.
    sign = 1.0 if clockwise else -1.0
    velocity = sign * speed * np.stack([np.sign(position[:, 1]), -np.sign(position[:, 0])], axis=1)
    return position, velocity


def test_loop_reward():
    position, velocity = _diamond(clockwise=True)
    np.testing.assert_allclose(_score("loop", position, velocity), 1.0)
    # Counter-clockwise only keeps the on-path third.
    np.testing.assert_allclose(_score("loop", *_diamond(clockwise=False)), 1 / 3)
    # Too slow, or off the path.
    assert _score("loop", position, velocity * 0.25).max() == pytest.approx(1 / 3)
    assert _score("loop", position * 0.5, np.zeros_like(velocity)).max() == 0.0


def _square_path(clockwise: bool, speed: float, inner: float = 0.2, outer: float = 0.3):
    """One point inside each of the top, right, bottom and left bands, moving along it."""
    mid = (inner + outer) / 2
    position = np.array([[0.0, mid], [mid, 0.0], [0.0, -mid], [-mid, 0.0]])
    velocity = np.array([[1.0, 0.0], [0.0, -1.0], [-1.0, 0.0], [0.0, 1.0]]) * speed
    return position, velocity if clockwise else -velocity


def test_square_reward():
    np.testing.assert_allclose(_score("square", *_square_path(True, 0.2)), 1.0)
    np.testing.assert_allclose(_score("square", *_square_path(True, 0.05)), 0.5)
    np.testing.assert_allclose(_score("square", *_square_path(False, 0.2)), 0.0)
    assert _score("square", [0.25, 0.25], [0.2, -0.2])[0] == 0.0  # corner
    assert _score("square", [0.1, 0.1], [0.2, 0.0])[0] == 0.0  # inside


def test_fast_slow_reward():
    position, _ = _square_path(True, 0.0, inner=0.2, outer=0.28)
    # Counter-clockwise: left along the top, down the left side, ...; slow on top and bottom.
    velocity = np.array([[-0.045, 0.0], [0.0, 0.095], [0.045, 0.0], [0.0, -0.095]])
    np.testing.assert_allclose(_score("fast_slow", position, velocity), 1.0)
    np.testing.assert_allclose(_score("fast_slow", position, -velocity), 0.0)
    # Too fast on top: 0.095 is 0.045 past the window (margin 0.01).
    assert _score("fast_slow", position[:1], [[-0.095, 0.0]])[0] == 0.0
    assert _score("fast_slow", [0.25, 0.25], [0.0, 0.095])[0] == 0.0  # corner
    assert _score("fast_slow", [0.29, 0.0], [0.0, 0.095])[0] == 0.0  # outside the band


def test_pointmass_env_reward_is_the_batch_reward():
    env = gym.make(env_id("pointmass_maze", "loop")).unwrapped
    position, velocity = _diamond(clockwise=True, n=4)
    env.reset(options={"state": np.concatenate([position[0], velocity[0]])})
    assert env.task.get_reward(env.physics) == pytest.approx(1.0)


# --- custom locomotion rewards ------------------------------------------------------------------


def _reward_at(domain, task, named_state=None):
    """The reward of a hand-made state: ``{(data field, joint name): value}`` over the default pose."""
    env = make_physics_env(domain, task)
    physics = env.physics
    with physics.reset_context():
        for (field, joint), value in (named_state or {}).items():
            getattr(physics.named.data, field)[joint] = value
    return env.task.get_reward(physics), physics


def test_walker_flip_reward():
    # The default pose stands upright at 1.3 m: stand reward 1.
    assert _reward_at("walker", "flip")[0] == pytest.approx(1 / 6)
    reward, physics = _reward_at("walker", "flip", {("qvel", "rooty"): 10.0})
    assert physics.named.data.subtree_angmom["torso"][1] > 5 and reward == pytest.approx(1.0)
    assert _reward_at("walker", "flip", {("qvel", "rooty"): -10.0})[0] == pytest.approx(1 / 6)
    # Half-way into the margin: move = 0.5.
    angmom_per_unit = physics.named.data.subtree_angmom["torso"][1] / 10.0
    reward = _reward_at("walker", "flip", {("qvel", "rooty"): 2.5 / angmom_per_unit})[0]
    assert reward == pytest.approx(3.5 / 6)


@pytest.mark.parametrize(
    "task, velocity, expected",
    [
        ("walk", 2.0, 1.0),
        ("walk", 1.0, 0.5),
        ("walk", -2.0, 0.0),
        ("walk_backward", -2.0, 1.0),
        ("walk_backward", 2.0, 0.0),
        ("run_backward", -10.0, 1.0),
        ("run_backward", -5.0, 0.5),
        ("run_backward", 10.0, 0.0),
    ],
)
def test_cheetah_speed_rewards(task, velocity, expected):
    assert _reward_at("cheetah", task, {("qvel", "rootx"): velocity})[0] == pytest.approx(expected)


def test_quadruped_stand_and_jump_rewards():
    sideways = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])
    assert _reward_at("quadruped", "stand")[0] == pytest.approx(1.0)
    assert _reward_at("quadruped", "stand", {("qpos", "root"): [0, 0, 1, *sideways]})[0] == pytest.approx(0.5)
    assert _reward_at("quadruped", "stand", {("qpos", "root"): [0, 0, 1, 0, 1, 0, 0]})[0] == pytest.approx(0.0)
    _, physics = _reward_at("quadruped", "jump")
    offset = physics.named.data.qpos["root"][2] - physics.named.data.subtree_com["torso"][2]
    assert _reward_at("quadruped", "jump", {("qpos", "root"): [0, 0, 1.5 + offset, 1, 0, 0, 0]})[0] == pytest.approx(1.0)
    assert _reward_at("quadruped", "jump", {("qpos", "root"): [0, 0, 0.5 + offset, 1, 0, 0, 0]})[0] == pytest.approx(0.75)
    reward = _reward_at("quadruped", "jump", {("qpos", "root"): [0, 0, 1.5 + offset, *sideways]})[0]
    assert reward == pytest.approx(0.5)


def test_env_pickles_by_name():
    import pickle

    env = gym.make(env_id("pointmass_maze", "reach_top_right"), reach_margin=0.015).unwrapped
    copy = pickle.loads(pickle.dumps(env))
    target = pointmass.ROOM_CENTERS[1]
    state = np.concatenate([target + [0.03, 0.0], [0.0, 0.0]])
    for e in (env, copy):
        e.reset(options={"state": state})
        assert e.task.get_reward(e.physics) == pytest.approx(0.1)
