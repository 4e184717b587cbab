"""Reward relabelling: score stored physics states with any task's reward."""

import functools
from typing import Any

import numpy as np

from sb3_latent.envs import humenv
from sb3_latent.envs.pointmass import PointMassMaze
from sb3_latent.envs.suite import REGISTERED_TASKS, TaskEnvironment, make_physics_env, parse_env_id


@functools.cache
def _scoring_env(env_id: str, **reward_kwargs: Any) -> TaskEnvironment:
    # One reusable physics per task: building a model costs far more than scoring a row.
    return make_physics_env(*parse_env_id(env_id), **reward_kwargs)


def relabel(env_id: str, physics_states: np.ndarray, actions: np.ndarray, **reward_kwargs: Any) -> np.ndarray:
    """
    The rewards a task gives to stored transitions.

    Row ``i`` is the step that ended in ``physics_states[i]`` after ``actions[i]``: the result is
    the reward the env returned for that step. Pointmass is scored in one vectorised call; the
    other domains set each state in ``physics.reset_context()`` (which runs the forward
    computations that fill the sensors) with the control set, then call the task reward. A task
    of :func:`~sb3_latent.envs.register_task` is scored by its batched reward if it has one, else
    the same way (:meth:`~sb3_latent.envs.custom.RegisteredTask.relabel`).

    :param env_id: a registered id such as ``sb3_latent/walker-flip-v0``
    :param physics_states: ``physics.get_state()`` rows, shape ``[N, state_size]`` (HumEnv:
        :func:`sb3_latent.envs.humenv.relabel`)
    :param actions: the actions, shape ``[N, action_dim]``
    :param reward_kwargs: the task arguments that change its reward (:func:`~sb3_latent.envs.reward_kwargs`,
        e.g. pointmass's ``reach_margin``)
    :return: rewards, shape ``[N]``, float64
    :raises ValueError: for a shape that does not fit the task, or a non-finite entry
    """
    domain, task = parse_env_id(env_id)
    if domain == humenv.DOMAIN:
        return humenv.relabel(task, physics_states, actions)
    env = _scoring_env(env_id, **reward_kwargs)
    state_size, action_dim = env.state_size, env.action_spec().shape[0]
    physics_states = np.asarray(physics_states, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.float64)
    if physics_states.ndim != 2 or physics_states.shape[1] != state_size:
        raise ValueError(f"{env_id}: expected physics_states of shape [N, {state_size}], got shape {physics_states.shape}")
    if actions.shape != (len(physics_states), action_dim):
        raise ValueError(
            f"{env_id}: expected actions of shape [{len(physics_states)}, {action_dim}] (one per state), "
            f"got shape {actions.shape}"
        )
    for name, array in (("physics_states", physics_states), ("actions", actions)):
        bad = ~np.isfinite(array).all(axis=1)
        if bad.any():
            first = int(np.argmax(bad))
            raise ValueError(f"{env_id}: {name} holds non-finite entries in {int(bad.sum())} rows (the first: row {first})")
    if task in REGISTERED_TASKS[domain]:
        # Looked up on every call: registering the name again replaces the reward.
        return REGISTERED_TASKS[domain][task].relabel(env.physics, physics_states, actions)
    if isinstance(env.task, PointMassMaze):
        return env.task.reward_fn(physics_states[:, :2], physics_states[:, 2:4], actions)
    physics, task_obj = env.physics, env.task
    rewards = np.empty(len(physics_states))
    for i, (state, action) in enumerate(zip(physics_states, actions, strict=False)):
        with physics.reset_context():
            physics.set_state(state)
            physics.set_control(action)
        rewards[i] = task_obj.get_reward(physics)
    return rewards
