"""HumEnv (Tirinzoni et al. 2025) tasks as ``sb3_latent/humenv-<task>-v0``, when humenv is installed.

HumEnv is not a dependency of sb3-latent: install it from its repository
(``pip install "humenv @ git+https://github.com/facebookresearch/humenv"``; the ``humenv`` name on
PyPI belongs to an unrelated package). This module imports it only when an env is built, so the
task names and ids are known without it.

The humanoid is stepped at 30 Hz (15 MuJoCo steps of 1/450 s per action); episodes last 300
steps and end in truncation; HumEnv itself never terminates. A physics state is MuJoCo's full
integration state (``mj_getState`` with ``mjSTATE_INTEGRATION``), so that restoring it
reproduces a trajectory to the bit.
"""

from __future__ import annotations

import functools
import importlib.util
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from sb3_latent.envs.checks import check_action, check_num_envs, check_state, copy_seeds, is_integer

DOMAIN = "humenv"
EPISODE_STEPS = 300
OBS_DIM = 358
ACTION_DIM = 69
#: HumEnv's 45 evaluation tasks (``humenv.STANDARD_TASKS``, the paper's HumEnv benchmark), in its order.
STANDARD_TASKS: tuple[str, ...] = (
    "move-ego-0-0", "move-ego-low-0-0", "headstand",
    *(f"move-ego-{angle}-{speed}" for angle in (0, -90, 90, 180) for speed in (2, 4)),
    *(f"move-ego-low-{angle}-2" for angle in (0, -90, 90, 180)),
    "jump-2",
    *(f"rotate-{axis}-{speed}-0.8" for axis in "xyz" for speed in (-5, 5)),
    *(f"raisearms-{left}-{right}" for left in "lmh" for right in "lmh"),
    "crouch-0", "sitonground", "lieonground-up", "lieonground-down", "split-0.5", "split-1",
    *(f"crawl-{height}-{speed}-{facing}" for facing in "ud" for height in (0.4, 0.5) for speed in (0, 2)),
)  # fmt: skip
#: All 54 reward tasks: the 45 and the 9 ``move-ego-0-2-raisearms-*`` (``humenv.ALL_TASKS``).
TASKS: tuple[str, ...] = STANDARD_TASKS + tuple(f"move-ego-0-2-raisearms-{left}-{right}" for left in "lmh" for right in "lmh")
STATE_INITS = ("Default", "Fall", "DefaultAndFall")
_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


def available() -> bool:
    """Whether humenv can be imported (the envs are registered only then)."""
    return importlib.util.find_spec("humenv") is not None


def _make_humenv(task: str, state_init: str, fall_prob: float, render_mode: str | None) -> Any:
    if task not in TASKS:
        raise ValueError(f"Unknown humenv task {task!r}, expected one of {TASKS}")
    if state_init not in STATE_INITS:
        raise ValueError(f"state_init={state_init!r}: expected one of {STATE_INITS} (the MoCap starts need motion data)")
    try:
        from humenv import HumEnv
    except ImportError as error:
        raise ImportError(
            'HumEnv envs need humenv: pip install "humenv @ git+https://github.com/facebookresearch/humenv" '
            "(not the unrelated `humenv` package on PyPI)"
        ) from error
    return HumEnv(task=task, state_init=state_init, fall_prob=fall_prob, render_mode=render_mode)


def _state_size(model: mujoco.MjModel) -> int:
    return mujoco.mj_stateSize(model, _STATE_SPEC)


def _set_state(model: mujoco.MjModel, data: mujoco.MjData, state: np.ndarray) -> None:
    """Restore an integration state and recompute everything derived from it."""
    mujoco.mj_setState(model, data, state, _STATE_SPEC)
    mujoco.mj_forward(model, data)


class HumEnvTaskEnv(gym.Env[np.ndarray, np.ndarray]):
    """One HumEnv reward task as a Gymnasium env with a flat float32 observation (358) and a
    float32 action Box(-1, 1, (69,)) (HumEnv's normalised PD targets, passed unchanged).

    ``reset(options={"state": s})`` starts an episode from the integration state ``s`` of
    :meth:`get_state`; the same actions then give the same observations and rewards, to the bit.
    Registered ids add a 300-step time limit (truncation).

    :param task: one of :data:`TASKS`.
    :param state_init: HumEnv's start states: ``"Default"`` (T-pose), ``"Fall"`` (dropped in a
        random orientation) or ``"DefaultAndFall"`` (Fall with probability ``fall_prob``).
    :param fall_prob: see ``state_init``.
    :param render_mode: ``None`` or ``"rgb_array"`` (needs a MuJoCo GL backend).
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, task: str, state_init: str = "Default", fall_prob: float = 0.3, render_mode: str | None = None) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"Unsupported render_mode {render_mode!r}, expected None or 'rgb_array'")
        self.task_name, self.state_init, self.fall_prob = task, state_init, fall_prob
        self.render_mode = render_mode
        self.humenv = _make_humenv(task, state_init, fall_prob, render_mode)
        self.model, self.data = self.humenv.model, self.humenv.data
        self.state_size = _state_size(self.model)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)

    def get_state(self) -> np.ndarray:
        """MuJoCo's integration state (time, qpos, qvel, ctrl, warm start, ...), float64."""
        state = np.empty(self.state_size)
        mujoco.mj_getState(self.model, self.data, state, _STATE_SPEC)
        return state

    def _observation(self) -> np.ndarray:
        return self.humenv.get_obs()["proprio"].astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode from HumEnv's start states, or from ``options["state"]``.

        :param seed: reseeds the start-state generator.
        :param options: ``{"state": physics_state}`` to restore a state.
        """
        super().reset(seed=seed)
        state = None if options is None else options.get("state")
        if state is None:
            self.humenv.reset(seed=seed)
        else:
            _set_state(self.model, self.data, check_state(state, self.state_size))
        return self._observation(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply one action (15 physics steps); never terminates.

        :param action: shape ``[69]``, in [-1, 1]; a non-finite entry is a ``ValueError``.
        """
        obs, reward, _, _, _ = self.humenv.step(check_action(action, self.action_space.shape))
        return obs["proprio"].astype(np.float32), float(reward), False, False, {}

    def render(self) -> np.ndarray | None:
        return self.humenv.render()

    def close(self) -> None:
        renderer = getattr(self.humenv, "renderer", None)
        if renderer is not None:
            renderer.close()


class HumEnvVectorEnv(VectorEnv):
    """``num_envs`` copies of one HumEnv task stepped in one call (``gymnasium.make_vec(id, num_envs=n)``).

    Each copy gives exactly the observations and rewards of :class:`HumEnvTaskEnv` from the same
    state and actions. Autoreset follows Gymnasium's ``NEXT_STEP`` mode (the step after a copy's
    episode ends resets it, with reward 0; its action is ignored). ``reset(seed=s)`` seeds copy
    ``i`` with ``s + i``; ``reset(options={"state": states})`` starts copy ``i`` from row ``i``.

    :param num_envs: number of copies.
    :param task: one of :data:`TASKS`.
    :param max_episode_steps: steps before truncation.
    :param env_kwargs: ``state_init`` and ``fall_prob`` of :class:`HumEnvTaskEnv`.
    """

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int, task: str, max_episode_steps: int = EPISODE_STEPS, **env_kwargs: Any) -> None:
        self.num_envs, self.max_episode_steps = check_num_envs(num_envs), max_episode_steps
        self.envs = [HumEnvTaskEnv(task, **env_kwargs) for _ in range(num_envs)]
        self.state_size = self.envs[0].state_size
        self.single_observation_space = self.envs[0].observation_space
        self.single_action_space = self.envs[0].action_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._step_count = np.zeros(num_envs, dtype=np.int64)
        self._needs_reset = np.ones(num_envs, dtype=bool)

    def get_state(self) -> np.ndarray:
        """The integration states of all copies, ``[num_envs, state_size]``, float64."""
        return np.stack([env.get_state() for env in self.envs])

    def _reset_one(self, index: int, seed: int | None = None, state: np.ndarray | None = None) -> np.ndarray:
        self._step_count[index] = 0
        self._needs_reset[index] = False
        return self.envs[index].reset(seed=seed, options=None if state is None else {"state": state})[0]

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every copy.

        :param seed: one seed (copy ``i`` gets ``seed + i``) or one per copy.
        :param options: ``{"state": states}``, shape ``[num_envs, state_size]``.
        """
        seeds = copy_seeds(seed, self.num_envs)
        super().reset(seed=seeds[0] if is_integer(seed) else None)
        states = None if options is None else options.get("state")
        if states is not None:
            states = np.asarray(states, dtype=np.float64)
            if states.shape != (self.num_envs, self.state_size):
                raise ValueError(
                    f"Expected physics states of shape ({self.num_envs}, {self.state_size}), got shape {states.shape}"
                )
            states = np.stack([check_state(row, self.state_size) for row in states])  # all checked before any copy resets
        obs = [self._reset_one(i, seeds[i], None if states is None else states[i]) for i in range(self.num_envs)]
        return np.stack(obs), {}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every copy (copies whose episode ended last step are reset instead).

        :param actions: shape ``[num_envs, 69]``; a non-finite entry is a ``ValueError`` (also in a copy that restarts).
        """
        actions = check_action(actions, self.action_space.shape)
        obs = np.empty(self.observation_space.shape, dtype=np.float32)
        rewards = np.zeros(self.num_envs)
        restarting = self._needs_reset.copy()
        for i, env in enumerate(self.envs):
            if restarting[i]:
                obs[i] = self._reset_one(i)
            else:
                obs[i], rewards[i], _, _, _ = env.step(actions[i])
        self._step_count[~restarting] += 1
        truncated = self._step_count >= self.max_episode_steps
        self._needs_reset = truncated.copy()
        return obs, rewards, np.zeros(self.num_envs, dtype=bool), truncated, {}

    def close_extras(self, **kwargs: Any) -> None:
        for env in self.envs:
            env.close()
        self.envs = []


@functools.cache
def _scoring_env(task: str) -> HumEnvTaskEnv:
    # One model per task: building it costs far more than scoring a row.
    return HumEnvTaskEnv(task)


def relabel(task: str, physics_states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """The rewards a HumEnv task gives to stored transitions (row ``i``: the step that ended in
    ``physics_states[i]`` after ``actions[i]``).

    :param task: one of :data:`TASKS`.
    :param physics_states: :meth:`HumEnvTaskEnv.get_state` rows ``[N, state_size]``, or
        ``[qpos, qvel]`` rows ``[N, nq + nv]`` (Meta Motivo's buffers: ``next_qpos``, ``next_qvel``).
    :param actions: ``[N, 69]``.
    :return: rewards ``[N]``, float64.
    """
    env = _scoring_env(task)
    model, reward = env.model, env.humenv.task
    physics_states = np.asarray(physics_states, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.float64)
    widths = (env.state_size, model.nq + model.nv)
    if physics_states.ndim != 2 or physics_states.shape[1] not in widths:
        raise ValueError(
            f"humenv-{task}: expected physics_states of shape [N, {widths[0]}] (get_state rows) or [N, {widths[1]}] "
            f"(qpos, qvel), got shape {physics_states.shape}"
        )
    if actions.shape != (len(physics_states), ACTION_DIM):
        raise ValueError(
            f"humenv-{task}: expected actions of shape [{len(physics_states)}, {ACTION_DIM}] (one per state), "
            f"got shape {actions.shape}"
        )
    data = mujoco.MjData(model)
    rewards = np.empty(len(physics_states))
    for i, (state, action) in enumerate(zip(physics_states, actions, strict=False)):
        if len(state) == env.state_size:
            mujoco.mj_setState(model, data, state, _STATE_SPEC)
        else:
            mujoco.mj_resetData(model, data)
            data.qpos[:], data.qvel[:] = state[: model.nq], state[model.nq :]
        data.ctrl[:] = action
        mujoco.mj_forward(model, data)
        rewards[i] = reward.compute(model, data)
    return rewards
