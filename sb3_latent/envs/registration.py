"""The Gymnasium ids of the tasks: :func:`register_envs` registers ``sb3_latent/<domain>-<task>-v0``
for every task, then the ids that other modules build on every task (the latent envs of
:mod:`sb3_latent.latent_env`, which add their registrar with :func:`add_registrar`), so that a task
registered later (:func:`~sb3_latent.envs.register_task`) gets all of its ids without this package
importing those modules."""

from collections.abc import Callable

import gymnasium as gym

from sb3_latent.envs import humenv
from sb3_latent.envs.suite import EPISODE_STEPS, TASKS, env_id, task_names

#: What :func:`register_envs` calls after registering the task envs (:func:`add_registrar`).
_REGISTRARS: list[Callable[[], None]] = []


def domains_with_envs() -> list[str]:
    """The domains whose task ids exist here: the four DMC ones, and HumEnv when humenv is installed."""
    return [*TASKS, humenv.DOMAIN] if humenv.available() else list(TASKS)


def add_registrar(registrar: Callable[[], None]) -> None:
    """Have :func:`register_envs` call ``registrar()`` after registering the task envs (once, however
    often it is added): how a module that builds an env on every task registers that env's ids,
    a task registered later included. ``registrar`` must skip the ids already registered."""
    if registrar not in _REGISTRARS:
        _REGISTRARS.append(registrar)


def register_envs() -> None:
    """Register ``sb3_latent/<domain>-<task>-v0`` for the 19 tasks and the registered ones
    (``gym.make`` and ``gym.make_vec``), and ``sb3_latent/humenv-<task>-v0`` for HumEnv's 54 when humenv
    is installed; then run the registrars (:func:`add_registrar`): the latent envs' ids of
    :func:`sb3_latent.latent_env.register_latent_envs`."""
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
    for registrar in _REGISTRARS:
        registrar()
