"""Tasks from a user's reward: any Python function of the physics becomes a task like the built-in ones.

``register_task("walker", "walk_backward", reward)`` adds ``sb3_latent/walker-walk_backward-v0`` and
``sb3_latent/walker-walk_backward-latent-v0``: the task env (exact restore, ``gym.make_vec``),
relabelling of stored states, zero-shot inference, LoLA, ReLA and the baselines all take them.
The start states, observations and actions are those of the domain's built-in tasks.
"""

from __future__ import annotations

import dataclasses
import numbers
import re
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from dm_control import mujoco
from dm_control.rl import control
from dm_control.suite import cheetah, quadruped, walker

from sb3_latent.envs import pointmass
from sb3_latent.envs.registration import register_envs
from sb3_latent.envs.suite import REGISTERED_TASKS, TASKS, domain_physics, env_id, make_physics_env, task_names

#: A reward: ``reward(physics, action) -> float``, called on the domain's dm_control Physics
#: after the step (positions, velocities, sensors and body poses are those of the new state).
Reward = Callable[[mujoco.Physics, np.ndarray], float]
#: The batched form of a reward: ``(physics_states [N, state_size], actions [N, action_dim]) -> [N]``.
BatchedReward = Callable[[np.ndarray, np.ndarray], np.ndarray]

_NAME = re.compile(r"[A-Za-z0-9_]+")
#: Rows of a relabelled batch on which a batched reward is checked against the reward.
_CHECKED_ROWS = 8
#: The largest reward magnitude taken: rewards are stored and regressed in float32, where a larger one is inf.
FLOAT32_MAX = float(np.finfo(np.float32).max)
FLOAT32_RANGE = "within float32's range (|r| <= 3.4e38), in which rewards are stored"


@dataclasses.dataclass(frozen=True)
class RegisteredTask:
    """
    A task of :func:`register_task`.

    :param domain: one of the keys of :data:`~sb3_latent.envs.TASKS`
    :param name: the task's name
    :param reward: ``reward(physics, action) -> float``
    :param batched_reward: ``batched_reward(physics_states, actions) -> rewards`` or ``None``
    """

    domain: str
    name: str
    reward: Reward
    batched_reward: BatchedReward | None = None

    @property
    def id(self) -> str:
        """The task env's id."""
        return env_id(self.domain, self.name)

    def score(self, physics: mujoco.Physics, action: np.ndarray, where: str) -> float:
        """
        The reward of one state, checked to be a finite real number.

        :param physics: the physics, in the state to score
        :param action: the action of the step that led to it
        :param where: the step or row scored, for the error messages (``"step 3 of the episode"``)
        :return: the reward
        """
        try:
            value = self.reward(physics, action)
        except Exception as error:
            raise RuntimeError(f"{self.id}: its reward raised {type(error).__name__} at {where}: {error}") from error
        # One number, also as an array of one element (what ``physics.named.data.qpos["rootz"]`` gives).
        array = np.asarray(value) if isinstance(value, (numbers.Number, np.generic, np.ndarray)) else None
        if array is None or array.size != 1 or array.dtype.kind not in "biuf":
            raise TypeError(
                f"{self.id}: its reward returned {value!r} ({type(value).__name__}) at {where}, expected a real number"
            )
        number = float(array.reshape(()))
        if not abs(number) <= FLOAT32_MAX:  # refuses NaN too
            raise ValueError(f"{self.id}: its reward returned {number} at {where}, expected a finite number {FLOAT32_RANGE}")
        return number

    def relabel(self, physics: mujoco.Physics, physics_states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """
        The rewards of stored transitions (see :func:`~sb3_latent.envs.relabel`): the batched reward
        if there is one (checked against the reward on the first rows), else the reward row by row.

        :param physics: a physics of the domain, to set each state in
        :param physics_states: ``[N, state_size]``
        :param actions: ``[N, action_dim]``
        :return: rewards ``[N]``, float64
        """

        def row(i: int) -> float:
            with physics.reset_context():
                physics.set_state(physics_states[i])
                physics.set_control(actions[i])
            return self.score(physics, actions[i].copy(), f"row {i} of the relabelled states")

        if self.batched_reward is None:
            return np.array([row(i) for i in range(len(physics_states))], dtype=np.float64)
        rewards = self._batched(physics_states, actions)
        for i in range(min(len(rewards), _CHECKED_ROWS)):
            one = row(i)
            if not np.isclose(rewards[i], one, rtol=1e-5, atol=1e-8):
                raise ValueError(
                    f"{self.id}: its batched reward gives {rewards[i]} on row {i} of the relabelled states but its reward "
                    f"gives {one}: the two must agree"
                )
        return rewards

    def _batched(self, physics_states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        where = f"{len(physics_states)} relabelled states"
        try:
            rewards = np.asarray(self.batched_reward(physics_states.copy(), actions.copy()))
        except Exception as error:
            raise RuntimeError(f"{self.id}: its batched reward raised {type(error).__name__} on {where}: {error}") from error
        if rewards.shape != (len(physics_states),) or rewards.dtype.kind not in "biuf":
            raise TypeError(
                f"{self.id}: its batched reward returned shape {rewards.shape} and dtype {rewards.dtype} on {where}, "
                f"expected real numbers of shape ({len(physics_states)},)"
            )
        bad = np.flatnonzero(~(np.abs(rewards) <= FLOAT32_MAX))
        if len(bad):
            raise ValueError(
                f"{self.id}: its batched reward returned {rewards[bad[0]]} on row {bad[0]} of the relabelled states "
                f"({len(bad)} rows not finite), expected finite numbers {FLOAT32_RANGE}"
            )
        return rewards.astype(np.float64)

    def make_task(
        self, random: int | np.random.RandomState | None = None, **task_kwargs: Any
    ) -> tuple[mujoco.Physics, control.Task, float]:
        """
        The task's physics, dm_control task and control timestep.

        :param random: seed or generator of the start states
        :param task_kwargs: pointmass only: ``start`` (see :func:`~sb3_latent.envs.pointmass.sample_start`)
        """
        if set(task_kwargs) - ({"start"} if self.domain == "pointmass_maze" else set()):
            raise TypeError(f"{self.id} takes no extra arguments but pointmass's start, got {sorted(task_kwargs)}")
        physics, control_timestep = domain_physics(self.domain)
        task_class = {
            "pointmass_maze": MazeRegistered,
            "walker": WalkerRegistered,
            "cheetah": CheetahRegistered,
            "quadruped": QuadrupedRegistered,
        }[self.domain]
        return physics, task_class(self, control_timestep, random=random, **task_kwargs), control_timestep


class _RegisteredReward:
    """
    Mixin of a domain's dm_control task: the reward of a :class:`RegisteredTask` replaces the task's.

    :param spec: the registered task
    :param control_timestep: seconds per env step (the step an error names is the physics time over it)
    :param kwargs: the domain task's arguments
    """

    def __init__(self, spec: RegisteredTask, control_timestep: float, **kwargs: Any) -> None:
        self._spec = spec
        self._control_timestep = control_timestep
        self._action = np.zeros(0)
        super().__init__(**kwargs)

    def before_step(self, action: np.ndarray, physics: mujoco.Physics) -> None:
        self._action = np.array(action, dtype=np.float64)
        super().before_step(action, physics)

    def get_reward(self, physics: mujoco.Physics) -> float:
        # Every episode starts at physics time 0 (reset_context resets the data).
        step = round(physics.data.time / self._control_timestep)
        return self._spec.score(physics, self._action.copy(), f"step {step} of the episode")


class MazeRegistered(_RegisteredReward, pointmass.MazeTask):
    """A registered pointmass task (start states as in the built-in tasks)."""


class WalkerRegistered(_RegisteredReward, walker.PlanarWalker):
    """A registered walker task (start states as in the built-in tasks)."""

    def __init__(self, spec: RegisteredTask, control_timestep: float, **kwargs: Any) -> None:
        super().__init__(spec, control_timestep, move_speed=0, **kwargs)


class CheetahRegistered(_RegisteredReward, cheetah.Cheetah):
    """A registered cheetah task (start states as in the built-in tasks)."""


class QuadrupedRegistered(_RegisteredReward, quadruped.Move):
    """A registered quadruped task (start states as in the built-in tasks)."""

    def __init__(self, spec: RegisteredTask, control_timestep: float, **kwargs: Any) -> None:
        super().__init__(spec, control_timestep, desired_speed=0, **kwargs)


def register_task(domain: str, name: str, reward: Reward, batched_reward: BatchedReward | None = None) -> str:
    """
    Make a reward a task: register ``sb3_latent/<domain>-<name>-v0`` and ``sb3_latent/<domain>-<name>-latent-v0``.

    The task has the start states, observations and actions of the domain's built-in tasks,
    and 1000-step episodes. ``reward(physics, action)`` is called after each step on the
    domain's dm_control Physics (``physics.torso_height()``, ``physics.named.data.qpos["rootz"]``,
    sensors and body poses are those of the new state), with the step's action as float64.
    Relabelling sets each stored state with ``physics.reset_context()`` (MuJoCo's forward
    computations, as after a step, acceleration sensors aside) and calls it again, so that it gives
    the rewards of the env. ``batched_reward(physics_states, actions)``, where given, is used for
    relabelling instead; it must agree with ``reward`` (checked on the first rows of each batch).

    A reward that raises, returns anything but a real number (or an array of one), or a non-finite one, stops the env
    with an error naming the task and the step (or the relabelled row). Registering a name again
    replaces its reward. The task exists in this process only: a subprocess or a Ray worker
    imports the registering module too (``--gym-packages``).

    :param domain: ``"pointmass_maze"``, ``"walker"``, ``"cheetah"`` or ``"quadruped"``
    :param name: letters, digits and underscores; not one of the domain's built-in tasks
    :param reward: ``reward(physics, action) -> float``
    :param batched_reward: optional ``(physics_states [N, state_size], actions [N, action_dim]) -> rewards [N]``
    :return: the task env's id
    """
    if domain not in TASKS:
        raise ValueError(f"Unknown domain {domain!r}, expected one of {tuple(TASKS)}")
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ValueError(f"Task name {name!r}: expected letters, digits and underscores only")
    if name in TASKS[domain]:
        raise ValueError(f"Task name {name!r} clashes with the built-in {domain} task of that name: choose another name")
    if not callable(reward):
        raise TypeError(f"{domain}-{name}: reward must be a function (physics, action) -> float, got {type(reward).__name__}")
    if batched_reward is not None and not callable(batched_reward):
        raise TypeError(
            f"{domain}-{name}: batched_reward must be a function (physics_states, actions) -> rewards or None, "
            f"got {type(batched_reward).__name__}"
        )
    REGISTERED_TASKS[domain][name] = RegisteredTask(domain, name, reward, batched_reward)
    register_envs()  # its task env, and its latent env (the registrar of sb3_latent.latent_env)
    return env_id(domain, name)


def _task_rewards(domain: str, task: str) -> tuple[Reward, BatchedReward | None]:
    """A task's reward and batched reward (pointmass built-ins and registered tasks that have one)."""
    if task in REGISTERED_TASKS[domain]:
        spec = REGISTERED_TASKS[domain][task]
        return spec.reward, spec.batched_reward
    task_obj = make_physics_env(domain, task).task
    if isinstance(task_obj, pointmass.PointMassMaze):
        reward_fn = task_obj.reward_fn
        return (
            lambda physics, action: task_obj.get_reward(physics),
            lambda states, actions: reward_fn(states[:, :2], states[:, 2:4], actions),
        )
    return lambda physics, action: task_obj.get_reward(physics), None


def combine(domain: str, name: str, tasks: Sequence[str], weights: Sequence[float] | None = None, mode: str = "sum") -> str:
    """
    Register a task whose reward combines existing tasks of a domain (built-in or registered):
    ``"sum"``, the weighted sum ``sum_i w_i r_i``; ``"product"``, ``prod_i r_i ** w_i`` (the
    dm_control way of requiring all the terms at once, e.g. standing while running).

    :param domain: the domain of every task
    :param name: the new task's name (see :func:`register_task`)
    :param tasks: the names of the tasks to combine
    :param weights: one per task (default 1 each)
    :param mode: ``"sum"`` or ``"product"``
    :return: the new task env's id
    """
    if mode not in ("sum", "product"):
        raise ValueError(f"combine mode {mode!r}: expected 'sum' or 'product'")
    if domain not in TASKS:
        raise ValueError(f"Unknown domain {domain!r}, expected one of {tuple(TASKS)}")
    if isinstance(tasks, str) or not tasks:
        raise ValueError(f"combine {domain}-{name}: tasks must be a non-empty list of task names, got {tasks!r}")
    unknown = [task for task in tasks if task not in task_names(domain)]
    if unknown:
        raise ValueError(
            f"combine {domain}-{name}: {unknown} are not tasks of {domain}, expected some of {task_names(domain)}"
        )
    weights = np.ones(len(tasks)) if weights is None else np.asarray(weights, dtype=np.float64)
    if weights.shape != (len(tasks),) or not np.isfinite(weights).all():
        raise ValueError(f"combine {domain}-{name}: expected {len(tasks)} finite weights (one per task), got {weights!r}")
    parts = [_task_rewards(domain, task) for task in tasks]
    rewards = [reward for reward, _ in parts]
    batched = [batch for _, batch in parts]

    def combined(physics: mujoco.Physics, action: np.ndarray) -> float:
        # A registered task's reward may give an array of one number.
        values = np.array([np.asarray(reward(physics, action), dtype=np.float64).reshape(()) for reward in rewards])
        return float(weights @ values) if mode == "sum" else float(np.prod(values**weights))

    def combined_batched(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        values = np.stack([batch(states, actions) for batch in batched])
        return weights @ values if mode == "sum" else np.prod(values ** weights[:, None], axis=0)

    return register_task(domain, name, combined, combined_batched if all(b is not None for b in batched) else None)
