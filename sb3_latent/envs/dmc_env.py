"""The Gymnasium env of one task: shimmy's dm_control bridge with a flat observation and state restore."""

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from dm_control import mujoco
from dm_control.rl import control
from gymnasium.utils import EzPickle
from shimmy.dm_control_compatibility import DmControlCompatibilityV0
from shimmy.utils.dm_env import dm_env_step2gym_step

from sb3_latent.envs.checks import check_action
from sb3_latent.envs.suite import make_physics_env

NON_FINITE_OBSERVATION = "the observation holds entries beyond float32's range (the physics diverged)"


def flatten_observation(observation: Mapping[str, Any]) -> np.ndarray:
    """
    Concatenate a dm_control observation dict, in its own key order, into one float32 vector.

    :param observation: the task's observation dict
    :return: the flat observation
    :raises control.PhysicsError: if an entry is not finite in float32
    """
    flat = np.concatenate([np.asarray(value, dtype=np.float64).ravel() for value in observation.values()]).astype(np.float32)
    if not np.isfinite(flat).all():
        raise control.PhysicsError(f"{NON_FINITE_OBSERVATION}, at indices {np.flatnonzero(~np.isfinite(flat)).tolist()}")
    return flat


#: Task arguments that change the reward (pointmass's ``reach_margin``); ``start`` changes only the start states.
REWARD_KWARGS = ("reach_margin",)


def reward_kwargs(env: gym.Env) -> dict[str, Any]:
    """The arguments of the task env inside ``env`` (wrappers allowed) that change its reward,
    e.g. ``{"reach_margin": 0.5}`` for ``gym.make(id, reach_margin=0.5)``; ``{}`` for the default reward."""
    try:
        task_kwargs = env.get_wrapper_attr("task_kwargs")
    except AttributeError:  # not a DMCTaskEnv (e.g. HumEnv): its reward has no arguments here
        return {}
    return {key: value for key, value in task_kwargs.items() if key in REWARD_KWARGS}


class DMCTaskEnv(DmControlCompatibilityV0):
    """
    One of the 19 tasks, or a task of :func:`~sb3_latent.envs.register_task`, as a Gymnasium env.

    Observations are the task's observation dict flattened to float32, actions a float32
    Box in [-1, 1] passed to MuJoCo unchanged (MuJoCo clamps them to each actuator's
    control range: quadruped's hips stop at 0.8). Episodes last 1000 steps and end in
    truncation. Start states are drawn by the task's own generator, reseeded by
    ``reset(seed=...)``.

    ``reset(options={"state": s})`` starts a new 1000-step episode from the physics state
    ``s`` (as returned by :meth:`get_state`); the same actions then give the same
    observations and rewards, to the bit. (The first observation of a restored episode can
    differ in acceleration sensors, quadruped's ``imu`` and ``force_torque``, which MuJoCo
    computes from the previous control.)

    :param domain: one of the keys of :data:`~sb3_latent.envs.TASKS`
    :param task: one of the tasks of that domain, or a registered one
    :param render_mode: ``None`` or ``"rgb_array"`` (needs a MuJoCo GL backend)
    :param render_kwargs: passed to ``physics.render`` (``width``, ``height``, ``camera_id``)
    :param task_kwargs: pointmass only: ``reach_margin`` and ``start``
    """

    def __init__(
        self,
        domain: str,
        task: str,
        render_mode: str | None = None,
        render_kwargs: dict[str, Any] | None = None,
        **task_kwargs: Any,
    ) -> None:
        # shimmy writes render_fps into self.metadata: give each instance its own dict.
        self.metadata = {"render_modes": ["rgb_array"], "render_fps": 0}
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"Unsupported render_mode {render_mode!r}, expected None or 'rgb_array'")
        super().__init__(make_physics_env(domain, task, **task_kwargs), render_mode, render_kwargs)
        # Pickle by name: the dm_control env itself cannot be pickled.
        EzPickle.__init__(self, domain, task, render_mode, render_kwargs, **task_kwargs)
        self.domain, self.task_name = domain, task
        #: The task's extra arguments (pointmass: ``reach_margin``, ``start``).
        self.task_kwargs: dict[str, Any] = dict(task_kwargs)
        obs_size = sum(int(np.prod(spec.shape)) for spec in self._env.observation_spec().values())
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(obs_size,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=self._env.action_spec().shape, dtype=np.float32)

    @property
    def physics(self) -> mujoco.Physics:
        """The dm_control Physics."""
        return self._env.physics

    @property
    def task(self) -> control.Task:
        """The dm_control task (``task.get_reward(physics)`` scores the current state)."""
        return self._env.task

    @property
    def state_size(self) -> int:
        """The size of :meth:`get_state`."""
        return self._env.state_size

    def get_state(self) -> np.ndarray:
        """The physics state (``physics.get_state()``: qpos, qvel, act), float64."""
        return self._env.physics.get_state()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """
        Start an episode from a drawn start state, or from ``options["state"]``.

        :param seed: reseeds the start-state generator
        :param options: ``{"state": physics_state}`` to restore a state
        :return: the first observation and an info dict
        """
        gym.Env.reset(self, seed=seed)
        if seed is not None:
            self.np_random = np.random.RandomState(seed=seed)
        state = None if options is None else options.get("state")
        timestep = self._env.reset() if state is None else self._env.reset_to_state(state)
        return flatten_observation(timestep.observation), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """
        Apply one action.

        :param action: shape ``[action_dim]``, in [-1, 1]; a non-finite entry is a ``ValueError``
        :return: observation, reward, terminated (always False), truncated, info
        :raises control.PhysicsError: if the physics diverges (a MuJoCo warning, or an observation
            beyond float32's range); the env is then back in its state from before the step
        """
        action = check_action(action, self.action_space.shape)
        physics, before, step_count = self._env.physics, self._env.physics.get_state(), self._env._step_count
        try:
            obs, reward, terminated, truncated, info = dm_env_step2gym_step(self._env.step(action))
            return flatten_observation(obs), float(reward), terminated, truncated, info
        except control.PhysicsError as error:
            with physics.reset_context():
                physics.set_state(before)
            self._env._step_count = step_count
            raise control.PhysicsError(f"{error}; the env is back in its state from before this step") from error
