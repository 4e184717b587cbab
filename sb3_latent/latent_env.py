"""The latent env: a task env whose action is the latent z of a frozen BFM.

One step of :class:`BFMLatentEnv` runs the BFM policy pi_z for one step of the task env, so
any SB3 algorithm with a Box action space searches the latent space directly (TD3 on this env
is the paper's TD3-z baseline), and LoLA reads the BFM, ``z_r`` and ``w_r`` from it.
"""

from __future__ import annotations

import math
import os
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.wrappers import OrderEnforcing, PassiveEnvChecker, RecordEpisodeStatistics, TimeLimit
from stable_baselines3.common.monitor import Monitor

from sb3_latent.bfm.base import BaseBFM
from sb3_latent.bfm.nn import check_latents
from sb3_latent.bfm.pretrained import bfm_folder, resolve_bfm
from sb3_latent.bfm.zero_shot import task_reward_weights
from sb3_latent.envs import DMCTaskEnv, add_registrar, domains_with_envs, env_id, parse_env_id, reward_kwargs, task_names


def latent_env_id(domain: str, task: str) -> str:
    """The id of a task's latent env, e.g. ``sb3_latent/pointmass_maze-reach_top_left-latent-v0``."""
    return env_id(domain, task).removesuffix("-v0") + "-latent-v0"


def register_latent_envs() -> None:
    """Register the latent env ``sb3_latent/<domain>-<task>-latent-v0`` of each of the 19 tasks, of
    HumEnv's 54 when humenv is installed, and of the registered ones (:func:`~sb3_latent.envs.register_task`):
    :class:`BFMLatentEnv` on the shipped model of the domain by default, any other with ``gym.make(id, bfm=path)``.
    :func:`~sb3_latent.envs.register_envs` calls it (this module adds it as a registrar)."""
    for domain in domains_with_envs():
        for task in task_names(domain):
            latent_id = latent_env_id(domain, task)
            if latent_id not in gym.registry:
                # No step limit here: the wrapped task env truncates its episodes itself.
                gym.register(
                    id=latent_id, entry_point="sb3_latent.latent_env:BFMLatentEnv", kwargs={"task_env": env_id(domain, task)}
                )


add_registrar(register_latent_envs)  # register_envs, for a task registered later too (register_task)


#: Wrappers that change no observation, reward or action (they end episodes, check the API or
#: record statistics). An algorithm that bypasses an env's wrappers refuses any other.
NEUTRAL_WRAPPERS: tuple[type[gym.Wrapper], ...] = (
    TimeLimit,
    OrderEnforcing,
    PassiveEnvChecker,
    RecordEpisodeStatistics,
    Monitor,
)


def changing_wrappers(env: gym.Env) -> list[str]:
    """The class names of the wrappers around ``env``, outermost first, that are not
    :data:`NEUTRAL_WRAPPERS`: those that may change its observations, rewards or actions."""
    names = []
    while isinstance(env, gym.Wrapper):
        if not isinstance(env, NEUTRAL_WRAPPERS):
            names.append(type(env).__name__)
        env = env.env
    return names


def _task_env_id(task_env: gym.Env) -> str:
    """The sb3_latent id of a task env, whose reward :func:`~sb3_latent.envs.relabel` can score."""
    unwrapped = task_env.unwrapped
    if task_env.spec is not None:
        id = task_env.spec.id
    elif isinstance(unwrapped, DMCTaskEnv):
        id = env_id(unwrapped.domain, unwrapped.task_name)
    else:
        id = type(unwrapped).__name__
    try:
        parse_env_id(id)
    except ValueError:
        raise ValueError(
            f"{id}: BFMLatentEnv needs a task env whose reward can be relabelled over the BFM's inference buffer, "
            "i.e. one of the sb3_latent task envs (sb3_latent.envs.all_env_ids())"
        ) from None
    return id


class BFMLatentEnv(gym.Env[np.ndarray, np.ndarray]):
    """A task env driven through a frozen BFM: the action is a latent z, one step runs pi_z once.

    The action space is ``Box(-1, 1, (d,))``: an action ``x`` is mapped onto the sphere of
    radius sqrt(d) by ``bfm.project_z`` (so tanh-squashed SB3 actors can output latents), and
    the env executes the deterministic BFM action ``pi_z(s)``, plus optional Gaussian noise in
    the task's action space clipped to [-1, 1]. Observations, rewards, truncation and
    ``reset(options={"state": s})`` are the task env's.

    At construction the task reward (with the task env's arguments that change it, such as
    pointmass's ``reach_margin``) is relabelled over the BFM's inference buffer to give
    the reward weights ``w_r`` (regression scale, for value estimates ``psi^T w_r``) and the
    zero-shot latent ``z_r = project(w_r)``.

    :param task_env: a task env, or its id (e.g. ``"sb3_latent/pointmass_maze-reach_top_left-v0"``).
    :param bfm: a BFM, the path of a checkpoint folder, the name of a shipped model (e.g.
        ``"pointmass_maze_hilp"``), or ``None`` for the default shipped model of the task's domain.
    :param action_noise: std of the Gaussian noise added to the executed env action.
    :param seed: seeds the action noise and the first reset of the task env.
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"]}

    def __init__(
        self,
        task_env: gym.Env | str,
        bfm: BaseBFM | str | os.PathLike | None = None,
        action_noise: float = 0.0,
        seed: int | None = None,
    ) -> None:
        if not isinstance(action_noise, (int, float)) or action_noise < 0:
            raise ValueError(f"action_noise must be a number >= 0, got {action_noise!r}")
        if not isinstance(task_env, (gym.Env, str)):
            raise TypeError(f"task_env must be a task env or its id, got {type(task_env).__name__}")
        if isinstance(task_env, str) and task_env not in gym.registry:
            parse_env_id(task_env)  # names the known tasks, and how a registered task reaches this process
        self.task_env = gym.make(task_env) if isinstance(task_env, str) else task_env
        self.task_id = _task_env_id(self.task_env)
        domain, _ = parse_env_id(self.task_id)
        bfm, source = resolve_bfm(bfm, domain)
        #: The checkpoint folder the BFM was loaded from (``None`` for a BFM passed as an object).
        self.bfm_path: str | None = None if source is None else str(bfm_folder(source).resolve())
        self.bfm = bfm
        source = self.bfm_path or type(bfm).__name__
        bfm.check_domain(self.task_id, domain, source=source)
        bfm.check_spaces(self.task_env.observation_space, self.task_env.action_space, source=source)

        #: The task env's arguments that change its reward (:func:`~sb3_latent.envs.reward_kwargs`), used by z_r's inference.
        self.reward_kwargs: dict[str, Any] = reward_kwargs(self.task_env)
        w_r = task_reward_weights(bfm, self.task_id, self.reward_kwargs).cpu().numpy().astype(np.float32)
        if not np.isfinite(w_r).all() or not w_r.any():
            raise ValueError(
                f"{source}: the reward of {self.task_id} is zero (or not finite) on every state of the inference buffer: "
                "no zero-shot latent can be inferred"
            )
        #: Reward weights at regression scale (for ``psi^T w_r``), float32 ``[d]``.
        self.w_r: np.ndarray = w_r
        #: Zero-shot latent ``project(w_r)`` on the sqrt(d) sphere, float32 ``[d]``.
        self.z_r: np.ndarray = bfm.project_z(w_r).cpu().numpy().astype(np.float32)
        #: ``z_r`` as an action of this env: ``project_z(z_r_action) == z_r``.
        self.z_r_action: np.ndarray = np.clip(self.z_r / math.sqrt(bfm.z_dim), -1.0, 1.0)

        self.action_noise = action_noise
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(bfm.z_dim,), dtype=np.float32)
        self.observation_space = self.task_env.observation_space
        self._first_reset_seed = seed
        if seed is not None:
            self._np_random = np.random.default_rng(seed)
        self._obs: np.ndarray | None = None

    @property
    def render_mode(self) -> str | None:  # type: ignore[override]
        return self.task_env.render_mode

    def get_state(self) -> np.ndarray:
        """The task env's physics state."""
        return self.task_env.unwrapped.get_state()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the task env (``options={"state": s}`` restores a physics state).

        :param seed: reseeds the task env's start states and the action noise.
        """
        if seed is None:
            seed, self._first_reset_seed = self._first_reset_seed, None
        else:
            self._first_reset_seed = None
        super().reset(seed=seed)
        self._obs, info = self.task_env.reset(seed=seed, options=options)
        return self._obs, info

    @torch.no_grad()
    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Run pi_z for one task-env step, with ``z = project_z(action)``.

        :return: the task env's step; ``info["env_action"]`` is the executed env action and
            ``info["z"]`` the latent.
        """
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float32)
        if action.shape != self.action_space.shape:
            raise ValueError(
                f"action has shape {action.shape}, expected {self.action_space.shape}: "
                f"a latent of the BFM's z_dim {self.bfm.z_dim}"
            )
        z = self.bfm.project_z(check_latents(torch.as_tensor(action), name="action (a latent)"))
        env_action = self.bfm.act(self._obs[None], z, deterministic=True)[0].cpu().numpy()
        if self.action_noise > 0:
            noise = self.np_random.normal(0.0, self.action_noise, size=env_action.shape)
            env_action = np.clip(env_action + noise, -1.0, 1.0).astype(np.float32)
        self._obs, reward, terminated, truncated, info = self.task_env.step(env_action)
        return self._obs, float(reward), terminated, truncated, {**info, "env_action": env_action, "z": z.cpu().numpy()}

    def render(self) -> Any:
        """The task env's frame."""
        return self.task_env.render()

    def close(self) -> None:
        self.task_env.close()
