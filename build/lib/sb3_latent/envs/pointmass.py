"""Pointmass in a four-room maze: model, start states and the seven task rewards.

The rewards are written once, vectorised over a batch of ``(position, velocity, control)``
rows, and shared by the single env, the batched env and relabelling, so that all three
return the same value to the bit.
"""

import collections
import os
from collections.abc import Callable

import numpy as np
from dm_control import mujoco
from dm_control.suite import base, common
from dm_control.utils import rewards

ASSET_PATH = os.path.join(os.path.dirname(__file__), "assets", "pointmass_maze.xml")

# Arena geometry, mirrored from ``assets/pointmass_maze.xml``.
ARENA_HALF_SIZE = 0.3
WALL_HALF_LENGTH = 0.18
WALL_HALF_THICKNESS = 0.02
AGENT_RADIUS = 0.01
JOINT_LIMIT = 0.29
CONTROL_TIMESTEP = 0.02
EPISODE_STEPS = 1000

ROOM_NAMES = ("top_left", "top_right", "bottom_left", "bottom_right")
ROOM_CENTERS = np.array([[-0.15, 0.15], [0.15, 0.15], [-0.15, -0.15], [0.15, -0.15]])
# The task start: uniform over this box of the top-left room, zero velocity.
TASK_START_LOW = np.array([-0.29, 0.15])
TASK_START_HIGH = np.array([-0.15, 0.29])

TARGET_RADIUS = 0.015
DEFAULT_REACH_MARGIN = 0.09
LOOP_RADIUS = 0.24
START_MODES = ("task", "uniform")

TASK_NAMES = (
    "reach_top_left",
    "reach_top_right",
    "reach_bottom_left",
    "reach_bottom_right",
    "loop",
    "square",
    "fast_slow",
)

# Reward of a batch: (position [N, 2], velocity [N, 2], control [N, 2]) -> [N].
BatchReward = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def room_of(xy: np.ndarray) -> np.ndarray:
    """
    Room index of each position: 0 top-left, 1 top-right, 2 bottom-left, 3 bottom-right.

    :param xy: positions, shape ``[..., 2]``
    :return: integer array of shape ``[...]``
    """
    xy = np.asarray(xy)
    if xy.shape[-1] != 2:
        raise ValueError(f"room_of expects positions of shape [..., 2], got {xy.shape}")
    right = xy[..., 0] >= 0
    bottom = xy[..., 1] < 0
    return right.astype(np.int64) + 2 * bottom.astype(np.int64)


def in_free_space(xy: np.ndarray) -> np.ndarray:
    """
    Whether the agent's centre can be at each position without overlapping a maze wall.

    :param xy: positions, shape ``[..., 2]``
    :return: boolean array of shape ``[...]``
    """
    xy = np.asarray(xy)
    ax, ay = np.abs(xy[..., 0]), np.abs(xy[..., 1])
    reach = WALL_HALF_LENGTH + AGENT_RADIUS
    half_width = WALL_HALF_THICKNESS + AGENT_RADIUS
    in_horizontal = (ax < reach) & (ay < half_width)
    in_vertical = (ay < reach) & (ax < half_width)
    inside = (ax <= JOINT_LIMIT) & (ay <= JOINT_LIMIT)
    return inside & ~in_horizontal & ~in_vertical


def sample_start(random: np.random.RandomState, start: str) -> np.ndarray:
    """
    Draw one start position.

    :param random: the generator of the env drawing the start
    :param start: ``"task"`` (the top-left box of the task definition) or ``"uniform"``
        (uniform over the free space of the whole maze, for data collection)
    :return: position, shape ``[2]``
    """
    if start == "task":
        return random.uniform(TASK_START_LOW, TASK_START_HIGH)
    if start == "uniform":
        # Rejection sampling: the walls cover under 7% of the arena.
        while True:
            xy = random.uniform(-JOINT_LIMIT, JOINT_LIMIT, size=2)
            if in_free_space(xy):
                return xy
    raise ValueError(f"Unknown start mode {start!r}, expected one of {START_MODES}")


def _reach_reward(target: np.ndarray, margin: float) -> BatchReward:
    def reward(position: np.ndarray, velocity: np.ndarray, control: np.ndarray) -> np.ndarray:
        delta = position - target
        distance = np.sqrt(delta[:, 0] * delta[:, 0] + delta[:, 1] * delta[:, 1])
        near = rewards.tolerance(distance, bounds=(0.0, TARGET_RADIUS), margin=margin)
        control_cost = rewards.tolerance(control, margin=1, value_at_margin=0, sigmoid="quadratic")
        small_control = ((control_cost[:, 0] + control_cost[:, 1]) / 2 + 4) / 5
        return near * small_control

    return reward


def loop_reward(position: np.ndarray, velocity: np.ndarray, control: np.ndarray) -> np.ndarray:
    """Clockwise around the diamond ``|x| + |y| = 0.24``, each velocity component in [0.06, 0.1]."""
    x, y = position[:, 0], position[:, 1]
    # In each quadrant the diamond's side is |x| + |y| = r, at distance | |x| + |y| - r | / sqrt(2).
    distance = np.abs(np.abs(x) + np.abs(y) - LOOP_RADIUS) / np.sqrt(2)
    on_path = rewards.tolerance(distance, bounds=(0, 0.02), margin=0.02, value_at_margin=0, sigmoid="linear")
    # Clockwise: rightwards in the top half, downwards in the right half.
    vx_forward = np.where(y >= 0, velocity[:, 0], -velocity[:, 0])
    vy_forward = np.where(x < 0, velocity[:, 1], -velocity[:, 1])
    vx_ok = rewards.tolerance(vx_forward, bounds=(0.06, 0.1), margin=0.01, sigmoid="linear")
    vy_ok = rewards.tolerance(vy_forward, bounds=(0.06, 0.1), margin=0.01, sigmoid="linear")
    return (on_path + vx_ok + vy_ok) / 3


def _band_sides(position: np.ndarray, inner: float, outer: float) -> tuple[np.ndarray, ...]:
    """Masks of the top, right, bottom and left bands ``inner < |coordinate| < outer``, corners excluded."""
    x, y = position[:, 0], position[:, 1]
    in_x = (np.abs(x) > inner) & (np.abs(x) < outer)
    in_y = (np.abs(y) > inner) & (np.abs(y) < outer)
    top = in_y & ~in_x & (y > 0)
    bottom = in_y & ~in_x & (y < 0)
    right = in_x & ~in_y & (x > 0)
    left = in_x & ~in_y & (x < 0)
    return top, right, bottom, left


def square_reward(position: np.ndarray, velocity: np.ndarray, control: np.ndarray) -> np.ndarray:
    """Clockwise in the band ``|x| > 0.2`` or ``|y| > 0.2``: 10 x speed along it, capped at 1."""
    top, right, bottom, left = _band_sides(position, 0.2, np.inf)
    vx, vy = velocity[:, 0], velocity[:, 1]
    along = np.select([top, right, bottom, left], [vx, -vy, -vx, vy], default=0.0)
    return 10 * np.clip(along, 0, 0.1)


def fast_slow_reward(position: np.ndarray, velocity: np.ndarray, control: np.ndarray) -> np.ndarray:
    """Counter-clockwise in the band ``0.2 < |coordinate| < 0.28``: slow on top and bottom, fast on the sides."""
    top, right, bottom, left = _band_sides(position, 0.2, 0.28)
    vx, vy = velocity[:, 0], velocity[:, 1]
    scores = [
        rewards.tolerance(vx, bounds=(-0.05, -0.04), margin=0.01, sigmoid="linear"),
        rewards.tolerance(vy, bounds=(0.09, 0.1), margin=0.01, sigmoid="linear"),
        rewards.tolerance(vx, bounds=(0.04, 0.05), margin=0.01, sigmoid="linear"),
        rewards.tolerance(vy, bounds=(-0.1, -0.09), margin=0.01, sigmoid="linear"),
    ]
    return np.select([top, right, bottom, left], scores, default=0.0)


def batch_reward(task: str, reach_margin: float = DEFAULT_REACH_MARGIN) -> BatchReward:
    """
    The vectorised reward of a pointmass task.

    :param task: one of :data:`TASK_NAMES`
    :param reach_margin: the distance over which the reach rewards decay (ExoRL's older variant: 0.015)
    :return: a function ``(position [N, 2], velocity [N, 2], control [N, 2]) -> reward [N]``
    """
    if task.startswith("reach_") and task[len("reach_") :] in ROOM_NAMES:
        return _reach_reward(ROOM_CENTERS[ROOM_NAMES.index(task[len("reach_") :])], reach_margin)
    others = {"loop": loop_reward, "square": square_reward, "fast_slow": fast_slow_reward}
    if task not in others:
        raise ValueError(f"Unknown pointmass task {task!r}, expected one of {TASK_NAMES}")
    return others[task]


class MazeTask(base.Task):
    """
    The maze's start states and observations, without a reward: the base of :class:`PointMassMaze`
    and of the pointmass tasks of :func:`~sb3_latent.envs.register_task`.

    :param start: see :func:`sample_start`
    :param random: seed or generator of the start states
    """

    def __init__(self, start: str = "task", random: int | np.random.RandomState | None = None) -> None:
        if start not in START_MODES:
            raise ValueError(f"Unknown start mode {start!r}, expected one of {START_MODES}")
        self.start = start
        super().__init__(random=random)

    def initialize_episode(self, physics: mujoco.Physics) -> None:
        physics.data.qpos[:] = sample_start(self.random, self.start)
        physics.data.qvel[:] = 0.0
        super().initialize_episode(physics)

    def get_observation(self, physics: mujoco.Physics) -> collections.OrderedDict:
        obs = collections.OrderedDict()
        obs["position"] = physics.data.qpos.copy()
        obs["velocity"] = physics.data.qvel.copy()
        return obs


class PointMassMaze(MazeTask):
    """
    One of the seven pointmass maze tasks.

    :param task: one of :data:`TASK_NAMES`
    :param reach_margin: see :func:`batch_reward`
    :param start: see :func:`sample_start`
    :param random: seed or generator of the start states
    """

    def __init__(
        self,
        task: str,
        reach_margin: float = DEFAULT_REACH_MARGIN,
        start: str = "task",
        random: int | np.random.RandomState | None = None,
    ) -> None:
        self.reward_fn = batch_reward(task, reach_margin)
        super().__init__(start=start, random=random)

    def get_reward(self, physics: mujoco.Physics) -> float:
        data = physics.data
        return float(self.reward_fn(data.qpos[None], data.qvel[None], data.ctrl[None])[0])


def load_physics() -> mujoco.Physics:
    """The maze's dm_control Physics (the dm_control common textures are reused for rendering)."""
    with open(ASSET_PATH) as file:
        return mujoco.Physics.from_xml_string(file.read(), common.ASSETS)
