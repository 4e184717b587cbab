"""The 19 DMC evaluation tasks as Gymnasium envs, physics snapshot/restore, reward relabelling, and
tasks from a user's reward (:func:`register_task`, :func:`combine`)."""

import warnings

import gymnasium as gym

with warnings.catch_warnings():
    # dm_control probes its GL backends on import; without a display GLFW warns although
    # nothing here renders (rendering users set MUJOCO_GL=egl or osmesa).
    warnings.filterwarnings("ignore", message=".*DISPLAY environment variable is missing")
    from sb3_latent.envs.custom import combine, register_task
    from sb3_latent.envs.dmc_env import DMCTaskEnv, flatten_observation
    from sb3_latent.envs.relabel import relabel
    from sb3_latent.envs.suite import (
        EPISODE_STEPS,
        TASKS,
        all_env_ids,
        env_id,
        make_physics_env,
        parse_env_id,
        task_names,
    )
    from sb3_latent.envs.vector import DMCVectorEnv

__all__ = [
    "EPISODE_STEPS",
    "TASKS",
    "DMCTaskEnv",
    "DMCVectorEnv",
    "all_env_ids",
    "combine",
    "env_id",
    "flatten_observation",
    "make_physics_env",
    "parse_env_id",
    "register_envs",
    "register_task",
    "relabel",
    "task_names",
]


def register_envs() -> None:
    """Register ``sb3_latent/<domain>-<task>-v0`` for the 19 tasks and the registered ones
    (``gym.make`` and ``gym.make_vec``); their latent envs are registered by
    :func:`sb3_latent.latent_env.register_latent_envs`."""
    for domain in TASKS:
        for task in task_names(domain):
            id = env_id(domain, task)
            if id not in gym.registry:
                gym.register(
                    id=id,
                    entry_point="sb3_latent.envs.dmc_env:DMCTaskEnv",
                    vector_entry_point="sb3_latent.envs.vector:DMCVectorEnv",
                    max_episode_steps=EPISODE_STEPS,
                    kwargs={"domain": domain, "task": task},
                )
