"""Zero-shot inference of task latents, and evaluation of latent policies on task envs."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from sb3_latent.bfm.base import BaseBFM
from sb3_latent.bfm.nn import check_latents
from sb3_latent.envs import parse_env_id, relabel
from sb3_latent.envs import reward_kwargs as env_reward_kwargs
from sb3_latent.envs.checks import is_integer


def _env_id(env: str | gym.Env) -> str:
    if isinstance(env, str):
        return env
    if env.spec is None:
        raise ValueError("the env has no spec id: pass the task's id, e.g. 'sb3_latent/pointmass_maze-reach_top_left-v0'")
    return env.spec.id


def task_reward_weights(bfm: BaseBFM, env: str | gym.Env, reward_kwargs: dict[str, Any] | None = None) -> torch.Tensor:
    """w_r for a task: its reward, relabelled over the model's inference buffer, regressed on
    the features (no env interaction).

    :param env: a task env or its id.
    :param reward_kwargs: the task arguments that change its reward (default: those of ``env``
        if it is an env, :func:`~sb3_latent.envs.reward_kwargs`; none for an id).
    """
    buffer = bfm.inference_buffer
    if buffer is None:
        raise ValueError("this BFM has no inference buffer: attach one with set_inference_buffer() before inferring z")
    env_id = _env_id(env)
    bfm.check_domain(env_id, parse_env_id(env_id)[0], source=type(bfm).__name__)
    if reward_kwargs is None:
        reward_kwargs = {} if isinstance(env, str) else env_reward_kwargs(env)
    rewards = relabel(env_id, buffer.next_physics, buffer.action, **reward_kwargs)
    with torch.no_grad():
        return bfm.reward_weights(buffer.next_observation, rewards.astype(np.float32))


def infer_task_z(bfm: BaseBFM, env: str | gym.Env, reward_kwargs: dict[str, Any] | None = None) -> torch.Tensor:
    """The zero-shot latent z_r = project(w_r) for a task env or id (see :func:`task_reward_weights`)."""
    return bfm.project_z(task_reward_weights(bfm, env, reward_kwargs))


def episode_returns(envs: gym.vector.VectorEnv, policy: Callable[[np.ndarray], np.ndarray], seed: int = 0) -> np.ndarray:
    """Returns of one full episode in each copy of ``envs``, acting with ``policy`` (a batch of
    observations -> a batch of actions); copy ``i`` starts from ``reset(seed=seed)``'s state ``i``."""
    obs, _ = envs.reset(seed=seed)
    returns = np.zeros(envs.num_envs)
    done = np.zeros(envs.num_envs, dtype=bool)
    while not done.all():
        obs, reward, terminated, truncated, _ = envs.step(policy(obs))
        returns += np.where(done, 0.0, reward)
        done |= terminated | truncated
    return returns


@torch.no_grad()
def evaluate_latents(
    bfm: BaseBFM,
    env_id: str,
    z: torch.Tensor | np.ndarray,
    n_episodes: int = 10,
    seed: int = 0,
    env_kwargs: dict[str, Any] | None = None,
) -> np.ndarray:
    """Returns of the deterministic policies pi_z over ``n_episodes`` full episodes, run as one
    batch of envs.

    :param z: one latent ``[d]`` used for every episode, or one per episode ``[n_episodes, d]``.
    :return: the episode returns, shape ``[n_episodes]``.
    """
    if not is_integer(n_episodes) or n_episodes < 1:
        raise ValueError(f"n_episodes must be a positive integer, got {n_episodes!r}")
    z = torch.as_tensor(z, dtype=torch.float32)
    if z.shape not in ((bfm.z_dim,), (n_episodes, bfm.z_dim)):
        raise ValueError(
            f"z has shape {tuple(z.shape)}, expected [{bfm.z_dim}] or [{n_episodes}, {bfm.z_dim}] "
            f"(z_dim {bfm.z_dim}, n_episodes {n_episodes})"
        )
    if env_id.endswith("-latent-v0"):
        raise ValueError(f"{env_id} is a latent env: pi_z runs on its task env, {env_id.replace('-latent-v0', '-v0')}")
    check_latents(z)
    envs = gym.make_vec(env_id, num_envs=n_episodes, **(env_kwargs or {}))
    try:
        bfm.check_spaces(envs.single_observation_space, envs.single_action_space, source=type(bfm).__name__)
        z = bfm.project_z(z).reshape(-1, bfm.z_dim).expand(n_episodes, -1)
        return episode_returns(envs, lambda obs: bfm.act(obs, z, deterministic=True).cpu().numpy(), seed)
    finally:
        envs.close()
