"""The 19 DMC evaluation tasks (and HumEnv's 54, when humenv is installed) as Gymnasium envs,
physics snapshot/restore, reward relabelling, and tasks from a user's reward (:func:`register_task`,
:func:`combine`)."""

import warnings

import gymnasium as gym

with warnings.catch_warnings():
    # dm_control probes its GL backends on import; without a display GLFW warns although
    # nothing here renders (rendering users set MUJOCO_GL=egl or osmesa).
    warnings.filterwarnings("ignore", message=".*DISPLAY environment variable is missing")
    from sb3_latent.envs import humenv
    from sb3_latent.envs.custom import combine, register_task
    from sb3_latent.envs.dmc_env import DMCTaskEnv, flatten_observation, reward_kwargs
    from sb3_latent.envs.relabel import relabel
    from sb3_latent.envs.suite import (
        EPISODE_STEPS,
        TASKS,
        all_env_ids,
        env_id,
        humenv_env_ids,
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
    "domains_with_envs",
    "humenv_env_ids",
    "env_id",
    "flatten_observation",
    "make_physics_env",
    "reward_kwargs",
    "parse_env_id",
    "register_envs",
    "register_task",
    "relabel",
    "task_names",
]


def domains_with_envs() -> list[str]:
    """The domains whose task ids exist here: the four DMC ones, and HumEnv when humenv is installed."""
    return [*TASKS, humenv.DOMAIN] if humenv.available() else list(TASKS)


def register_envs() -> None:
    """Register ``sb3_latent/<domain>-<task>-v0`` for the 19 tasks and the registered ones
    (``gym.make`` and ``gym.make_vec``), and ``sb3_latent/humenv-<task>-v0`` for HumEnv's 54 when humenv
    is installed; their latent envs are registered by :func:`sb3_latent.latent_env.register_latent_envs`."""
    for domain in domains_with_envs():
        for task in task_names(domain):
            id = env_id(domain, task)
            if id not in gym.registry and domain == humenv.DOMAIN:
                gym.register(
                    id=id,
                    entry_point="sb3_latent.envs.humenv:HumEnvTaskEnv",
                    vector_entry_point="sb3_latent.envs.humenv:HumEnvVectorEnv",
                    max_episode_steps=humenv.EPISODE_STEPS,
                    kwargs={"task": task},
                )
            elif id not in gym.registry:
                gym.register(
                    id=id,
                    entry_point="sb3_latent.envs.dmc_env:DMCTaskEnv",
                    vector_entry_point="sb3_latent.envs.vector:DMCVectorEnv",
                    max_episode_steps=EPISODE_STEPS,
                    kwargs={"domain": domain, "task": task},
                )
