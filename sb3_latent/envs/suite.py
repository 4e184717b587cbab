"""The 19 tasks as dm_control environments: stock suite tasks, the custom ones of TASKS.md, the maze;
and the tasks a user registers (:mod:`sb3_latent.envs.custom`)."""

from typing import Any

import dm_env
import mujoco as mj
import numpy as np
from dm_control import mujoco
from dm_control.rl import control
from dm_control.suite import cheetah, common, quadruped, walker
from dm_control.utils import rewards

from sb3_latent.envs import humenv, pointmass

# The checks of env inputs live in envs.checks (humenv needs them and this module needs humenv);
# the redundant aliases keep them importable from here, where they were first.
from sb3_latent.envs.checks import MAX_STATE_VALUE as MAX_STATE_VALUE
from sb3_latent.envs.checks import check_action as check_action
from sb3_latent.envs.checks import check_num_envs as check_num_envs
from sb3_latent.envs.checks import check_state
from sb3_latent.envs.checks import copy_seeds as copy_seeds
from sb3_latent.envs.checks import is_integer as is_integer

EPISODE_STEPS = 1000

TASKS: dict[str, tuple[str, ...]] = {
    "pointmass_maze": pointmass.TASK_NAMES,
    "walker": ("stand", "walk", "run", "flip"),
    "cheetah": ("run", "walk", "walk_backward", "run_backward"),
    "quadruped": ("walk", "run", "stand", "jump"),
}

#: The tasks of :func:`~sb3_latent.envs.register_task`, per domain: name -> its
#: :class:`~sb3_latent.envs.custom.RegisteredTask` (they exist in the process that registered them).
REGISTERED_TASKS: dict[str, dict[str, Any]] = {domain: {} for domain in TASKS}

_NAMESPACE = "sb3_latent"
_VERSION = "v0"


def env_id(domain: str, task: str) -> str:
    """
    The Gymnasium id of a task, e.g. ``sb3_latent/walker-flip-v0``.

    :param domain: one of the keys of :data:`TASKS`
    :param task: one of the tasks of that domain, or a task registered with :func:`~sb3_latent.envs.register_task`
    :return: the registered id
    """
    _check_task(domain, task)
    return f"{_NAMESPACE}/{domain}-{task}-{_VERSION}"


def all_env_ids() -> list[str]:
    """The ids of all 19 DMC tasks (the HumEnv ids: :func:`humenv_env_ids`)."""
    return [env_id(domain, task) for domain, tasks in TASKS.items() for task in tasks]


def humenv_env_ids() -> list[str]:
    """The ids of the 54 HumEnv tasks (registered when humenv is installed)."""
    return [env_id(humenv.DOMAIN, task) for task in humenv.TASKS]


def parse_env_id(id: str) -> tuple[str, str]:
    """
    Inverse of :func:`env_id`.

    :param id: an id such as ``sb3_latent/cheetah-run_backward-v0`` or ``sb3_latent/humenv-jump-2-v0``
    :return: ``(domain, task)``
    """
    prefix, suffix = f"{_NAMESPACE}/", f"-{_VERSION}"
    name = id[len(prefix) : -len(suffix)] if id.startswith(prefix) and id.endswith(suffix) else ""
    domain, _, task = name.partition("-")
    if (domain not in TASKS and domain != humenv.DOMAIN) or task not in task_names(domain):
        registered = [env_id(d, t) for d, tasks in REGISTERED_TASKS.items() for t in tasks]
        raise ValueError(
            f"Unknown env id {id!r}, expected one of {all_env_ids() + registered} or sb3_latent/humenv-<task>-v0 "
            f"for a HumEnv task{_REGISTER_HINT}"
        )
    return domain, task


def task_names(domain: str) -> tuple[str, ...]:
    """The tasks of a domain: its built-in ones (:data:`TASKS`, or HumEnv's 54), then those registered in this process."""
    if domain == humenv.DOMAIN:
        return humenv.TASKS
    if domain not in TASKS:
        raise ValueError(f"Unknown domain {domain!r}, expected one of {(*TASKS, humenv.DOMAIN)}")
    return TASKS[domain] + tuple(REGISTERED_TASKS[domain])


# A task registered in another process (a subprocess, a Ray worker) is unknown here.
_REGISTER_HINT = (
    " (a task of sb3_latent.envs.register_task exists only in a process that imported the module registering it: "
    "pass that module to --gym-packages)"
)


def _check_task(domain: str, task: str) -> None:
    if task not in task_names(domain):
        raise ValueError(f"Unknown {domain} task {task!r}, expected one of {task_names(domain)}{_REGISTER_HINT}")


class WalkerFlip(walker.PlanarWalker):
    """Walker flip: the stand reward times a bonus for the torso's angular momentum about y."""

    def __init__(self, random: int | np.random.RandomState | None = None) -> None:
        super().__init__(move_speed=0, random=random)

    def get_reward(self, physics: walker.Physics) -> float:
        # With move_speed 0 the stock reward is the stand reward.
        stand_reward = super().get_reward(physics)
        # MuJoCo fills the subtree momenta only on demand (for a sensor): compute them here.
        mj.mj_subtreeVel(physics.model.ptr, physics.data.ptr)
        angular_momentum = physics.named.data.subtree_angmom["torso"][1]
        move = rewards.tolerance(angular_momentum, bounds=(5, float("inf")), margin=5, value_at_margin=0, sigmoid="linear")
        return stand_reward * (5 * move + 1) / 6


class CheetahSpeed(cheetah.Cheetah):
    """
    Cheetah moving at least at a given signed speed.

    :param speed: the speed above which the reward is 1
    :param backward: reward running backwards (negative x velocity) instead
    """

    def __init__(self, speed: float, backward: bool = False, random: int | np.random.RandomState | None = None) -> None:
        self.speed = speed
        self.backward = backward
        super().__init__(random=random)

    def get_reward(self, physics: cheetah.Physics) -> float:
        signed_speed = -physics.speed() if self.backward else physics.speed()
        return rewards.tolerance(
            signed_speed, bounds=(self.speed, float("inf")), margin=self.speed, value_at_margin=0, sigmoid="linear"
        )


def quadruped_upright(physics: quadruped.Physics) -> float:
    """1 when the torso's z-axis points up, decaying linearly to 0 upside down."""
    return rewards.tolerance(physics.torso_upright(), bounds=(1, float("inf")), margin=2, value_at_margin=0, sigmoid="linear")


class QuadrupedStand(quadruped.Move):
    """Quadruped stand: the upright reward alone (start states as in the stock walk task)."""

    def __init__(self, random: int | np.random.RandomState | None = None) -> None:
        super().__init__(desired_speed=0, random=random)

    def get_reward(self, physics: quadruped.Physics) -> float:
        return quadruped_upright(physics)


class QuadrupedJump(QuadrupedStand):
    """Quadruped jump: upright times a reward for raising the centre of mass to 1 m."""

    def get_reward(self, physics: quadruped.Physics) -> float:
        height = physics.named.data.subtree_com["torso"][2]
        jump = rewards.tolerance(height, bounds=(1.0, float("inf")), margin=1.0, value_at_margin=0.5, sigmoid="linear")
        return quadruped_upright(physics) * jump


class TaskEnvironment(control.Environment):
    """
    A ``control.Environment`` with an exact step limit that can also start an episode from a physics state.

    :param physics: the task's physics
    :param task: the task
    :param control_timestep: seconds per env step
    """

    def __init__(self, physics: mujoco.Physics, task: control.Task, control_timestep: float) -> None:
        super().__init__(physics, task, time_limit=EPISODE_STEPS * control_timestep, control_timestep=control_timestep)
        # time_limit / control_timestep is a float division that can land on either side of 1000.
        self._step_limit = EPISODE_STEPS

    @property
    def n_sub_steps(self) -> int:
        """Physics steps per env step."""
        return self._n_sub_steps

    @property
    def state_size(self) -> int:
        """The size of ``physics.get_state()``."""
        model = self._physics.model
        return model.nq + model.nv + model.na

    def reset_to_state(self, state: np.ndarray) -> dm_env.TimeStep:
        """
        Start a new episode from a physics state (step counter fresh, 1000 steps to go).

        :param state: a ``physics.get_state()`` vector
        :return: the first time step
        """
        state = check_state(state, self.state_size)
        self._reset_next_step = False
        self._step_count = 0
        with self._physics.reset_context():
            self._physics.set_state(state)
        # The end of ``Task.initialize_episode``: lets the task refresh anything drawn from the state.
        self._task.after_step(self._physics)
        observation = self._task.get_observation(self._physics)
        return dm_env.TimeStep(dm_env.StepType.FIRST, None, None, observation)


def _stock(loader, random) -> tuple[mujoco.Physics, control.Task, float]:
    env = loader(random=random)
    return env.physics, env.task, env.control_timestep()


def domain_physics(domain: str) -> tuple[mujoco.Physics, float]:
    """
    A domain's dm_control Physics and control timestep, as its stock suite tasks build them
    (quadruped: the floor of the stock run task, 20 s at 5 m/s).

    :param domain: one of the keys of :data:`TASKS`
    :return: the physics and the seconds per env step
    """
    if domain == "pointmass_maze":
        return pointmass.load_physics(), pointmass.CONTROL_TIMESTEP
    if domain == "walker":
        return walker.Physics.from_xml_string(*walker.get_model_and_assets()), 0.025
    if domain == "cheetah":
        physics = cheetah.Physics.from_xml_string(*cheetah.get_model_and_assets())
        return physics, physics.timestep()
    if domain == "quadruped":
        return quadruped.Physics.from_xml_string(quadruped.make_model(floor_size=100), common.ASSETS), 0.02
    raise ValueError(f"Unknown domain {domain!r}, expected one of {tuple(TASKS)}")


def make_physics_env(
    domain: str,
    task: str,
    random: int | np.random.RandomState | None = None,
    **task_kwargs,
) -> TaskEnvironment:
    """
    Build one of the 19 tasks, or a registered one, as a dm_control environment.

    MuJoCo's solver warm start is disabled in every model, so that the next state is a
    function of ``physics.get_state()`` and the control alone: restoring a state then
    reproduces a trajectory to the bit.

    :param domain: one of the keys of :data:`TASKS`
    :param task: one of the tasks of that domain (:func:`task_names`)
    :param random: seed or generator of the start states
    :param task_kwargs: pointmass only: ``reach_margin`` and ``start`` (see :class:`~sb3_latent.envs.pointmass.PointMassMaze`;
        a registered pointmass task takes ``start`` only)
    :return: the environment
    """
    if domain not in TASKS:
        raise ValueError(f"{domain!r} is not a DMC domain: expected one of {tuple(TASKS)}")
    _check_task(domain, task)
    if task_kwargs and domain != "pointmass_maze":
        raise TypeError(f"{domain} tasks take no extra arguments, got {sorted(task_kwargs)}")
    if task in REGISTERED_TASKS[domain]:
        physics, task_obj, control_timestep = REGISTERED_TASKS[domain][task].make_task(random, **task_kwargs)
    elif domain == "pointmass_maze":
        physics = pointmass.load_physics()
        task_obj = pointmass.PointMassMaze(task, random=random, **task_kwargs)
        control_timestep = pointmass.CONTROL_TIMESTEP
    elif domain == "walker":
        if task == "flip":
            physics, control_timestep = domain_physics(domain)
            task_obj = WalkerFlip(random=random)
        else:
            physics, task_obj, control_timestep = _stock(getattr(walker, task), random)
    elif domain == "cheetah":
        if task == "run":
            physics, task_obj, control_timestep = _stock(cheetah.run, random)
        else:
            physics, control_timestep = domain_physics(domain)
            speed = 10.0 if task.startswith("run") else 2.0
            task_obj = CheetahSpeed(speed, backward=task.endswith("backward"), random=random)
    else:
        if task in ("walk", "run"):
            physics, task_obj, control_timestep = _stock(getattr(quadruped, task), random)
        else:
            # The floor of the stock walk task: 20 s at 0.5 m/s.
            physics = quadruped.Physics.from_xml_string(quadruped.make_model(floor_size=10), common.ASSETS)
            task_obj = (QuadrupedStand if task == "stand" else QuadrupedJump)(random=random)
            control_timestep = 0.02
    physics.model.opt.disableflags |= mj.mjtDisableBit.mjDSBL_WARMSTART
    return TaskEnvironment(physics, task_obj, control_timestep)
