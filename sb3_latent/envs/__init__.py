"""The 19 DMC evaluation tasks (and HumEnv's 54, when humenv is installed) as Gymnasium envs,
physics snapshot/restore, reward relabelling, and tasks from a user's reward (:func:`register_task`,
:func:`combine`)."""

import warnings

with warnings.catch_warnings():
    # dm_control probes its GL backends on import; without a display GLFW warns although
    # nothing here renders (rendering users set MUJOCO_GL=egl or osmesa).
    warnings.filterwarnings("ignore", message=".*DISPLAY environment variable is missing")
    from sb3_latent.envs.custom import combine, register_task
    from sb3_latent.envs.dmc_env import DMCTaskEnv, flatten_observation, reward_kwargs
    from sb3_latent.envs.registration import add_registrar, domains_with_envs, register_envs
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
    "add_registrar",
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
