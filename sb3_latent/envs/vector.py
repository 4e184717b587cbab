"""Batched stepping of n copies of a task, bypassing the per-step overhead of ``control.Environment``."""

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from dm_control.mujoco import engine
from dm_control.rl import control
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from sb3_latent.envs import pointmass
from sb3_latent.envs.checks import check_action, check_num_envs, check_state, copy_seeds, is_integer
from sb3_latent.envs.dmc_env import NON_FINITE_OBSERVATION, flatten_observation
from sb3_latent.envs.suite import EPISODE_STEPS, make_physics_env


def physics_stepper(physics: engine.Physics, n_sub_steps: int) -> Callable[[], None]:
    """
    ``physics.step(n_sub_steps)`` on MuJoCo handles fetched once.

    dm_control's legacy stepping (Euler integrators) finishes the pending step with
    ``mj_step2``, takes the remaining ``n_sub_steps - 1`` steps, then runs ``mj_step1`` so that
    the fields derived from positions and velocities are up to date; a MuJoCo warning raised
    during the step is a :class:`~dm_control.rl.control.PhysicsError`. The stepper does the
    same, to the bit, without the attribute lookups and context manager of each
    ``physics.step`` call (LoLA on cheetah: ``benchmarks/results/ab_compare/``). Other set-ups
    (RK4, non-legacy stepping) get ``physics.step`` itself.

    :param physics: a dm_control physics
    :param n_sub_steps: physics steps per env step
    :return: a function that takes one env step of the physics
    """
    if not physics.legacy_step or physics.model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4:
        return lambda: physics.step(n_sub_steps)
    model, data = physics.model.ptr, physics.data.ptr
    warnings = data.warning.number  # a view: MuJoCo counts each warning's occurrences in it
    before = np.empty_like(warnings)

    def step() -> None:
        np.copyto(before, warnings)
        mujoco.mj_step2(model, data)
        if n_sub_steps > 1:
            mujoco.mj_step(model, data, n_sub_steps - 1)
        mujoco.mj_step1(model, data)
        raised = warnings > before
        if raised.any():
            raise control.PhysicsError(warning_message(raised))

    return step


def warning_message(raised: np.ndarray) -> str:
    """dm_control's message for the MuJoCo warnings (bad qacc, qpos, qvel...) flagged in ``raised``, one flag per warning."""
    names = [name for name, new in zip(mujoco.mjtWarning.__members__, raised, strict=False) if new]
    return f"Physics state is invalid. Warning(s) raised: {', '.join(names)}"


class DMCVectorEnv(VectorEnv):
    """
    ``num_envs`` copies of one task, stepped in one call; the vector entry point of every id
    (``gymnasium.make_vec(id, num_envs=n)``).

    Each copy gives exactly the observations and rewards of the single env
    (:class:`~sb3_latent.envs.dmc_env.DMCTaskEnv`) from the same state and actions. The copies
    of a built-in pointmass task are stepped with ``mujoco.mj_step`` and scored in one numpy call;
    the other tasks step their dm_control Physics objects directly and call the task reward.

    Autoreset follows Gymnasium's ``NEXT_STEP`` mode: the step after a copy's episode ends
    resets that copy, returning its first observation with reward 0 and no termination or
    truncation (its action is ignored). Episodes only end in truncation.

    A copy whose physics diverges (a MuJoCo warning, or an observation that overflows float32)
    makes ``step`` raise dm_control's :class:`~dm_control.rl.control.PhysicsError`, naming the
    copy, after every copy is put back in its state from before that step (step counts unchanged).

    ``reset(seed=s)`` seeds copy ``i`` with ``s + i``, so that it starts where a single env
    reset with that seed does; ``reset(options={"state": states})`` starts every copy from a
    row of ``states`` (shape ``[num_envs, state_size]``).

    :param num_envs: number of copies
    :param domain: one of the keys of :data:`~sb3_latent.envs.TASKS`
    :param task: one of the tasks of that domain, or a registered one
    :param max_episode_steps: steps before truncation
    :param task_kwargs: pointmass only: ``reach_margin`` and ``start``
    """

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int,
        domain: str,
        task: str,
        max_episode_steps: int = EPISODE_STEPS,
        **task_kwargs: Any,
    ) -> None:
        self.num_envs = check_num_envs(num_envs)
        self.domain, self.task_name = domain, task
        self.max_episode_steps = max_episode_steps
        self.envs = [make_physics_env(domain, task, **task_kwargs) for _ in range(num_envs)]
        self.state_size = self.envs[0].state_size
        obs_size = sum(int(np.prod(spec.shape)) for spec in self.envs[0].observation_spec().values())
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(obs_size,), dtype=np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, shape=self.envs[0].action_spec().shape, dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._step_count = np.zeros(num_envs, dtype=np.int64)
        self._needs_reset = np.ones(num_envs, dtype=bool)
        self._batched_pointmass = isinstance(self.envs[0].task, pointmass.PointMassMaze)
        if self._batched_pointmass:
            # Raw MuJoCo handles and array views, fetched once: property lookups cost more than mj_step here.
            self._mj = [(env.physics.model.ptr, env.physics.data.ptr) for env in self.envs]
            self._qpos = [data.qpos for _, data in self._mj]
            self._qvel = [data.qvel for _, data in self._mj]
            self._ctrl = [data.ctrl for _, data in self._mj]
            self._warnings = [data.warning.number for _, data in self._mj]
            self._reward_fn = self.envs[0].task.reward_fn
            assert self.state_size == self._qpos[0].size + self._qvel[0].size, "pointmass has no actuator state"
        else:
            self._physics_steps = [physics_stepper(env.physics, env.n_sub_steps) for env in self.envs]

    def get_state(self) -> np.ndarray:
        """The physics states of all copies, shape ``[num_envs, state_size]``, float64."""
        if self._batched_pointmass:  # qpos and qvel, read from the views (get_state costs more than mj_step here)
            return np.concatenate([np.stack(self._qpos), np.stack(self._qvel)], axis=1)
        return np.stack([env.physics.get_state() for env in self.envs])

    def _reset_one(self, index: int, state: np.ndarray | None = None) -> np.ndarray:
        env = self.envs[index]
        timestep = env.reset() if state is None else env.reset_to_state(state)
        self._step_count[index] = 0
        self._needs_reset[index] = False
        return flatten_observation(timestep.observation)

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """
        Reset every copy.

        :param seed: one seed (copy ``i`` gets ``seed + i``) or one per copy
        :param options: ``{"state": states}`` to start from physics states, shape ``[num_envs, state_size]``
        :return: observations ``[num_envs, obs_size]`` and an (empty) info dict
        """
        seeds = copy_seeds(seed, self.num_envs)
        super().reset(seed=seeds[0] if is_integer(seed) else None)
        for env, env_seed in zip(self.envs, seeds, strict=False):
            if env_seed is not None:
                env.task._random = np.random.RandomState(env_seed)
        states = None if options is None else options.get("state")
        if states is None:
            obs = [self._reset_one(i) for i in range(self.num_envs)]
        else:
            states = np.asarray(states, dtype=np.float64)
            if states.shape != (self.num_envs, self.state_size):
                raise ValueError(
                    f"Expected physics states of shape ({self.num_envs}, {self.state_size}), got shape {states.shape}"
                )
            rows = [check_state(row, self.state_size) for row in states]  # every row checked before any copy resets
            obs = [self._reset_one(i, row) for i, row in enumerate(rows)]
        return np.stack(obs), {}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """
        Step every copy (copies whose episode ended last step are reset instead).

        :param actions: shape ``[num_envs, action_dim]``, in [-1, 1]; a non-finite entry is a
            ``ValueError`` (also in a copy that restarts, whose action is otherwise ignored)
        :return: observations, rewards, terminations (all False), truncations, an (empty) info dict
        """
        actions = check_action(actions, self.action_space.shape)
        restarting = self._needs_reset.copy()
        before = self.get_state()
        try:
            if self._batched_pointmass:
                obs, rewards = self._step_pointmass(actions, restarting)
            else:
                obs, rewards = self._step_physics(actions, restarting)
        except control.PhysicsError as error:
            for index in np.flatnonzero(~restarting):
                with self.envs[index].physics.reset_context() as physics:
                    physics.set_state(before[index])
            raise control.PhysicsError(f"{error}; every copy is back in its state from before this step") from error
        for index in np.flatnonzero(restarting):
            obs[index] = self._reset_one(index)
            rewards[index] = 0.0
        self._step_count[~restarting] += 1
        truncated = self._step_count >= self.max_episode_steps
        self._needs_reset = truncated.copy()
        return obs, rewards, np.zeros(self.num_envs, dtype=bool), truncated, {}

    def _step_pointmass(self, actions: np.ndarray, skip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        warnings_before = np.stack(self._warnings)
        for i, (model, data) in enumerate(self._mj):
            if not skip[i]:
                self._ctrl[i][:] = actions[i]
                mujoco.mj_step(model, data)
        raised = (np.stack(self._warnings) > warnings_before) & ~skip[:, None]
        if raised.any():
            index = int(np.flatnonzero(raised.any(axis=1))[0])
            raise control.PhysicsError(f"copy {index}: {warning_message(raised[index])}")
        position, velocity = np.stack(self._qpos), np.stack(self._qvel)
        rewards = self._reward_fn(position, velocity, actions)
        obs = np.concatenate([position, velocity], axis=1).astype(np.float32)
        overflowed = ~np.isfinite(obs).all(axis=1)
        if overflowed.any():
            raise control.PhysicsError(f"copy {np.flatnonzero(overflowed)[0]}: {NON_FINITE_OBSERVATION}")
        return obs, rewards

    def _step_physics(self, actions: np.ndarray, skip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        obs = np.zeros(self.observation_space.shape, dtype=np.float32)
        rewards = np.zeros(self.num_envs)
        for i, env in enumerate(self.envs):
            if skip[i]:
                continue
            # What control.Environment.step does, without its TimeStep bookkeeping.
            physics, task = env.physics, env.task
            try:
                task.before_step(actions[i], physics)
                self._physics_steps[i]()
                task.after_step(physics)
                rewards[i] = task.get_reward(physics)
                obs[i] = flatten_observation(task.get_observation(physics))
            except control.PhysicsError as error:
                raise control.PhysicsError(f"copy {i}: {error}") from error
        return obs, rewards

    def close_extras(self, **kwargs: Any) -> None:
        """Free the MuJoCo data of every copy."""
        for env in self.envs:
            env.physics.free()
        self.envs = []
