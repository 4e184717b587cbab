"""LoLA: Lookahead Latent Adaptation (paper Section 3.2, Algorithm 2 in Appendix B)."""

from __future__ import annotations

import copy
import math
import numbers
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from gymnasium.wrappers import TimeLimit
from stable_baselines3.common.base_class import BaseAlgorithm, maybe_make_env
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnvWrapper, VecMonitor

from sb3_latent.arguments import check_argument_types, check_learning_rate, check_seed, check_total_timesteps
from sb3_latent.bfm.base import BaseBFM
from sb3_latent.bfm.checkpoint import checked_fingerprint
from sb3_latent.bfm.nn import project_to_sphere
from sb3_latent.envs import EPISODE_STEPS
from sb3_latent.latent_env import BFMLatentEnv, changing_wrappers
from sb3_latent.lola.policies import LatentGaussianPolicy
from sb3_latent.serialization import PickleFreeSaveMixin

SelfLoLA = TypeVar("SelfLoLA", bound="LoLA")

#: Task-env constructor arguments that do not describe the task (not passed to the rollout envs).
_NON_TASK_KWARGS = ("domain", "task", "render_mode", "render_kwargs")


#: The most lookahead rollouts per update: each is a MuJoCo env of the batch built by :meth:`LoLA._setup_task`.
MAX_TRAJECTORIES = 4096


def _episode_limits(env: gym.Env) -> list[int]:
    """The step limits of the ``TimeLimit`` wrappers around ``env``."""
    limits = []
    while isinstance(env, gym.Wrapper):
        if isinstance(env, TimeLimit):
            limits.append(env._max_episode_steps)
        env = env.env
    return limits


def check_discount(gamma: Any, name: str) -> float:
    """``gamma`` if it is a discount in (0, 1], else a ``ValueError`` naming it as ``name``."""
    if not (isinstance(gamma, numbers.Real) and not isinstance(gamma, bool) and 0 < gamma <= 1):  # NaN fails the comparison
        raise ValueError(f"{name} must be a discount in (0, 1], got {gamma!r}")
    return float(gamma)


def rloo_advantages(returns: th.Tensor) -> th.Tensor:
    """Leave-one-out advantages ``R_i - 1/(k-1) sum_{j != i} R_j`` within each start state's
    group (the bracket of paper Eq. ``lola_loss``).

    :param returns: ``[m, k]``: k returns from each of m start states.
    :return: ``[m, k]``.
    """
    k = returns.shape[-1]
    if k < 2:
        raise ValueError(f"the leave-one-out baseline needs at least 2 latents per start state, got {k}")
    return returns - (returns.sum(-1, keepdim=True) - returns) / (k - 1)


def rloo_gradient(returns: th.Tensor, latents: th.Tensor, mean: th.Tensor, log_std: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """The RLOO estimate of the gradient of ``E_{z ~ N(mean, exp(log_std)^2)}[R(z)]`` (paper Eq.
    ``lola_loss``): ``1/(mk) sum_{b,i} (R_bi - mean_{j != i} R_bj) grad log N(z_bi; mean, std)``.

    :param returns: ``[m, k]`` returns of the latents.
    :param latents: ``[m, k, d]`` the raw latents drawn from the Gaussian (before projection).
    :param mean: ``[d]`` the Gaussian's mean.
    :param log_std: ``[d]`` its log standard deviation.
    :return: the gradient (of the return, to ascend) with respect to ``mean`` and to ``log_std``, each ``[d]``.
    """
    advantages = rloo_advantages(returns).unsqueeze(-1)
    std = log_std.exp()
    noise = (latents - mean) / std
    # grad_mean log N = (z - mean) / std^2, grad_log_std log N = ((z - mean) / std)^2 - 1.
    grad_mean = (advantages * noise / std).mean(dim=(0, 1))
    grad_log_std = (advantages * (noise.square() - 1.0)).mean(dim=(0, 1))
    return grad_mean, grad_log_std


class VisitedStates:
    """D_online: a ring buffer of the physics states visited by the rollouts.

    :param capacity: the most states kept (the oldest are overwritten).
    :param state_size: the size of a physics state.
    """

    def __init__(self, capacity: int, state_size: int) -> None:
        self.states = np.zeros((capacity, state_size))
        self.size = 0
        self._next = 0

    def add(self, states: np.ndarray) -> None:
        rows = (self._next + np.arange(len(states))) % len(self.states)
        self.states[rows] = states
        self._next = (self._next + len(states)) % len(self.states)
        self.size = min(self.size + len(states), len(self.states))

    def sample(self, n: int) -> np.ndarray:
        """``n`` states drawn uniformly (with replacement)."""
        return self.states[np.random.randint(self.size, size=n)]


class _DeterministicPolicy(th.nn.Module):
    """``bfm.act(obs, z, deterministic=True)`` as a module, so that tracing records the BFM's
    weights as parameters (shared, not copied) even when they require grad."""

    def __init__(self, bfm: BaseBFM) -> None:
        super().__init__()
        self.bfm = bfm

    def forward(self, obs: th.Tensor, z: th.Tensor) -> th.Tensor:
        return self.bfm.act(obs, z, deterministic=True)


def batched_policy(bfm: BaseBFM, n: int) -> Callable[[th.Tensor, th.Tensor], th.Tensor]:
    """The deterministic ``pi_z(s)`` of a batch of ``n`` (observations ``[n, obs_dim]``, latents
    ``[n, d]``): ``bfm.act`` traced once for that shape, then frozen and passed through
    ``torch.jit.optimize_for_inference``; ``bfm.act`` itself where a model cannot be traced.

    At LoLA's batch sizes the eager call is dominated by per-op overhead, which tracing and
    freezing (the weights become constants: the BFM is frozen during adaptation) remove
    (measured: ``benchmarks/results/ab_compare/``). The outputs match ``bfm.act`` up to float
    rounding (about 1e-6). The trace goes through a module holding the BFM, so a model whose
    weights still require grad (one built in memory rather than loaded) is traced too.
    """

    def act(obs: th.Tensor, z: th.Tensor) -> th.Tensor:
        return bfm.act(obs, z, deterministic=True)

    example = (th.zeros(n, bfm.obs_dim, device=bfm.device), bfm.project_z(th.ones(n, bfm.z_dim, device=bfm.device)))
    try:
        with warnings.catch_warnings(), th.no_grad():
            warnings.simplefilter("ignore", th.jit.TracerWarning)
            # torch >= 2.10 marks jit.trace deprecated; it has no cheap replacement on CPU
            # yet (torch.compile needs a compiler and seconds of warm-up, and was no faster here).
            warnings.simplefilter("ignore", DeprecationWarning)
            traced = th.jit.trace(_DeterministicPolicy(bfm), example, check_trace=False)
    except RuntimeError:
        return act
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            return th.jit.optimize_for_inference(th.jit.freeze(traced.eval()))
    except RuntimeError:
        return traced


@dataclass
class _Task:
    """What LoLA takes from its latent env (never saved: rebuilt from the env)."""

    bfm: BaseBFM
    w_r: th.Tensor
    z_r: th.Tensor
    gamma: float
    act: Callable[[th.Tensor, th.Tensor], th.Tensor]
    rollout_env: gym.vector.VectorEnv
    visited: VisitedStates


class LoLA(PickleFreeSaveMixin, BaseAlgorithm):
    """Lookahead Latent Adaptation (Sikchi et al., 2025, Section 3.2).

    A Gaussian N(mu, sigma) over the latents of a frozen BFM, mu initialised at the zero-shot
    latent z_r, is improved by gradient ascent on the n-step lookahead return

    ``R(s_0, z) = sum_{t<n} gamma^t r_{t+1} + gamma^n psi(s_n, pi_z(s_n), z)^T w_r``

    (w_r, the reward weights at regression scale, never the projected z_r). Each update draws
    ``m = n_trajectories / n_latents_per_state`` start states from nu (with probability
    ``reset_prob`` a fresh start of the task, else a state visited by earlier rollouts), k
    latents per start state, rolls all ``m * k`` trajectories out together in one batch of
    task envs restored to those states (one batched BFM forward per step), and steps mu
    (and log sigma if learned) along the leave-one-out (RLOO) gradient estimate
    (:func:`rloo_gradient`); mu is then projected back onto the sqrt(d) sphere.

    ``num_timesteps`` counts every env step of the rollouts. LoLA runs no full episodes while
    training, so it records no ``rollout/ep_rew_mean``: its rollouts' lookahead returns are
    logged as ``lola/lookahead_return_mean``, and honest episode returns of the mean policy
    come from an ``EvalCallback``. Callbacks' ``on_step`` is called once per env step.

    :param policy: ``"BFMPolicy"`` (:class:`LatentGaussianPolicy`) or a subclass of it.
    :param env: a :class:`~sb3_latent.latent_env.BFMLatentEnv`, its id, or a ``DummyVecEnv`` of
        such envs (only the first is read: LoLA steps its own batch of task envs, built from the
        task id). Since those rollouts bypass the env's wrappers, a latent env (or its task env)
        wrapped in anything but :data:`~sb3_latent.latent_env.NEUTRAL_WRAPPERS`, or a VecEnv
        wrapper other than ``VecMonitor``, is refused: a reward or observation change would have no effect.
    :param learning_rate: step size of mu (paper sweep: 0.05, 0.1), or a schedule; finite and > 0.
    :param n_trajectories: trajectories per update, m * k (paper: 10).
    :param n_latents_per_state: latents k rolled out from each start state (paper: 5).
    :param lookahead_horizon: rollout length n (paper sweep: 50, 100, 250).
    :param reset_prob: probability p that a start state is a fresh start of the task rather
        than a visited state (paper sweep: 0, 0.2, 0.5).
    :param gamma: discount in (0, 1]; ``None`` uses the BFM's (that of its successor features).
    :param bootstrap: add the BFM's value of the last state (``False``: the no-R ablation).
    :param z_init: ``"zero_shot"`` (mu = z_r) or ``"random"`` (a latent from the BFM's prior: the no-I ablation).
    :param buffer_size: visited states kept for nu.
    :param tensorboard_log: the log folder for TensorBoard (if None, no logging).
    :param policy_kwargs: arguments of the policy (``log_std_init``, ``learn_std``, ``optimizer_class``).
    :param verbose: 0 no output, 1 info, 2 debug.
    :param seed: seed of the random generators.
    :param device: torch device of the policy.
    :param _init_setup_model: whether to build the policy at construction.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"BFMPolicy": LatentGaussianPolicy}
    policy: LatentGaussianPolicy

    def __init__(
        self,
        policy: str | type[LatentGaussianPolicy],
        env: GymEnv | str | None,
        learning_rate: float | Schedule = 0.15,
        n_trajectories: int = 10,
        n_latents_per_state: int = 5,
        lookahead_horizon: int = 250,
        reset_prob: float = 0.0,
        gamma: float | None = None,
        bootstrap: bool = True,
        z_init: str = "zero_shot",
        buffer_size: int = 100_000,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "cpu",
        _init_setup_model: bool = True,
    ) -> None:
        if env is None and _init_setup_model:
            raise ValueError(
                "LoLA needs a latent env: a BFMLatentEnv or an id such as 'sb3_latent/pointmass_maze-reach_top_left-latent-v0'"
            )
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,
            seed=seed,
            supported_action_spaces=(spaces.Box,),
        )
        initial_rate = learning_rate(1.0) if callable(learning_rate) else learning_rate
        if not (isinstance(initial_rate, numbers.Real) and math.isfinite(initial_rate) and initial_rate > 0):
            raise ValueError(f"learning_rate must be finite and > 0 (or a schedule starting so), got {initial_rate!r}")
        self.n_trajectories = n_trajectories
        self.n_latents_per_state = n_latents_per_state
        self.lookahead_horizon = lookahead_horizon
        self.reset_prob = reset_prob
        self.gamma = gamma
        self.bootstrap = bootstrap
        self.z_init = z_init
        self.buffer_size = buffer_size
        self.skipped_updates = 0
        self._skipped_in_a_row = 0
        #: SHA-256 of the BFM's weights (saved with the model, checked against the env's BFM on load).
        self.bfm_fingerprint: str | None = None
        #: The task adapted to: its id and the arguments that change its reward (saved, checked like the BFM).
        self.adapted_task: list[Any] | None = None
        self._task: _Task | None = None
        if _init_setup_model:
            self._setup_model()

    # -- setup ---------------------------------------------------------------------------
    def _check_hyperparameters(self) -> None:
        """Refuse values that would break LoLA; run by :meth:`_setup_model`, so for a model
        being loaded (whose zip may hold anything) as for a new one."""
        check_seed("LoLA", self.seed)
        check_argument_types(
            "LoLA",
            ints={
                "n_trajectories": self.n_trajectories,
                "n_latents_per_state": self.n_latents_per_state,
                "lookahead_horizon": self.lookahead_horizon,
                "buffer_size": self.buffer_size,
            },
            bools={"bootstrap": self.bootstrap},
            numbers={"reset_prob": self.reset_prob},
        )
        if self.buffer_size < 1:
            raise ValueError(f"buffer_size must be at least 1 (visited states kept for nu), got {self.buffer_size}")
        k, n = self.n_latents_per_state, self.n_trajectories
        if k < 2:
            raise ValueError(f"n_latents_per_state must be at least 2 (leave-one-out baseline), got {k}")
        if n < k or n % k:
            raise ValueError(f"n_trajectories ({n}) must be a positive multiple of n_latents_per_state ({k})")
        if n > MAX_TRAJECTORIES:
            raise ValueError(
                f"n_trajectories={n}: at most {MAX_TRAJECTORIES} (one MuJoCo env each, built up front; the paper uses 10)"
            )
        if not 1 <= self.lookahead_horizon <= EPISODE_STEPS:
            raise ValueError(f"lookahead_horizon must be in [1, {EPISODE_STEPS}], got {self.lookahead_horizon}")
        if not 0.0 <= self.reset_prob <= 1.0:
            raise ValueError(f"reset_prob must be in [0, 1], got {self.reset_prob}")
        if self.z_init not in ("zero_shot", "random"):
            raise ValueError(f"z_init must be 'zero_shot' or 'random', got {self.z_init!r}")
        if self.gamma is not None:
            check_discount(self.gamma, "gamma")

    def _update_learning_rate(self, optimizers: Any) -> None:
        """SB3's, refusing a schedule that gives a negative or non-finite rate."""
        check_learning_rate("LoLA", self.lr_schedule(self._current_progress_remaining), self._current_progress_remaining)
        super()._update_learning_rate(optimizers)

    def _setup_model(self) -> None:
        self._check_hyperparameters()
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self.policy = self.policy_class(self.observation_space, self.action_space, self.lr_schedule, **self.policy_kwargs)
        self.policy = self.policy.to(self.device)
        if self.env is not None:
            self._setup_task()
            task = self._task
            self.policy.set_mean(task.z_r if self.z_init == "zero_shot" else task.bfm.sample_z(1)[0])

    def _latent_env(self, env: GymEnv) -> BFMLatentEnv:
        """The BFMLatentEnv behind ``env`` (a VecEnv), checked against the BFM and the task this
        model was adapted on, if any (a latent z means nothing on another model's latent space,
        and z_r, w_r are one task's); every copy of the VecEnv must be the same task on the same
        BFM, none wrapped in what LoLA's own rollouts would bypass, and none cut shorter than the
        lookahead rollouts."""
        wrappers = []
        while isinstance(env, VecEnvWrapper):
            if not isinstance(env, VecMonitor):
                wrappers.append(type(env).__name__)
            env = env.venv
        if not isinstance(env, DummyVecEnv):
            raise ValueError(f"LoLA reads its latent env in-process: pass it or a DummyVecEnv, not a {type(env).__name__}")
        for i, copy_env in enumerate(env.envs):
            latent_env = copy_env.unwrapped
            if not isinstance(latent_env, BFMLatentEnv):
                raise ValueError(f"LoLA adapts the latent of a BFM: it needs a BFMLatentEnv, got {type(latent_env).__name__}")
            wrappers += changing_wrappers(copy_env) + changing_wrappers(latent_env.task_env)
            if wrappers:
                raise ValueError(
                    f"LoLA rolls out its own batch of {latent_env.task_id} envs, built from the id: the wrappers {wrappers} "
                    f"(around the latent env of copy {i}, its task env or the VecEnv) would have no effect on them. "
                    "Remove them; ReLA and the TD3 baselines step a wrapped task env as it is"
                )
            limit = min(_episode_limits(copy_env) + _episode_limits(latent_env.task_env), default=EPISODE_STEPS)
            if limit < self.lookahead_horizon:
                raise ValueError(
                    f"{latent_env.task_id}: its episodes end after {limit} steps (copy {i}), but LoLA's lookahead "
                    f"rollouts run lookahead_horizon={self.lookahead_horizon} steps: set lookahead_horizon <= {limit}"
                )
            task = [latent_env.task_id, latent_env.reward_kwargs]
            if self.adapted_task is not None and task != list(self.adapted_task):
                raise ValueError(
                    f"LoLA adapted to {self.adapted_task[0]} {self.adapted_task[1] or ''} (its z_r and w_r); copy {i} of "
                    f"the env is {task[0]} {task[1] or ''}: start a new model for that task"
                )
            source = latent_env.bfm_path or type(latent_env.bfm).__name__
            self.bfm_fingerprint = checked_fingerprint(latent_env.bfm, self.bfm_fingerprint, source)
            self.adapted_task = task
        return env.envs[0].unwrapped

    def _setup_task(self, latent_env: BFMLatentEnv | None = None) -> None:
        """Read the BFM, w_r and z_r from the latent env (``latent_env`` if already checked by
        :meth:`_latent_env`, else ``self.env``'s) and build the batch of rollout envs."""
        latent_env = latent_env or self._latent_env(self.env)
        spec_kwargs = latent_env.task_env.spec.kwargs if latent_env.task_env.spec is not None else {}
        task_kwargs = {k: v for k, v in spec_kwargs.items() if k not in _NON_TASK_KWARGS}
        rollout_env = gym.make_vec(latent_env.task_id, num_envs=self.n_trajectories, **task_kwargs)
        try:
            # nu needs exact restores: check that states round-trip through the batch.
            rollout_env.reset(seed=self.seed)
            states = rollout_env.get_state()
            rollout_env.reset(options={"state": states})
            restored = np.array_equal(rollout_env.get_state(), states)
        except (AttributeError, TypeError, KeyError, NotImplementedError) as error:
            raise ValueError(
                f"{latent_env.task_id}: LoLA restores start states, but its vector env "
                f"({type(rollout_env).__name__}) cannot get_state() / reset(options={{'state': ...}}): {error}"
            ) from error
        if not restored:
            raise ValueError(f"{latent_env.task_id}: reset(options={{'state': s}}) does not restore the state s exactly")
        bfm, source = latent_env.bfm, latent_env.bfm_path or type(latent_env.bfm).__name__
        self._task = _Task(
            bfm=bfm,
            w_r=th.as_tensor(latent_env.w_r, device=bfm.device),
            z_r=th.as_tensor(latent_env.z_r, device=self.device),
            gamma=check_discount(bfm.config.discount, f"config.discount of {source}") if self.gamma is None else self.gamma,
            act=batched_policy(bfm, self.n_trajectories),
            rollout_env=rollout_env,
            visited=VisitedStates(self.buffer_size, states.shape[1]),
        )

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """SB3's ``set_env``; an env on another BFM than the model's is refused before anything changes."""
        env = self._wrap_env(maybe_make_env(env, self.verbose), self.verbose)
        latent_env = self._latent_env(env)
        super().set_env(env, force_reset=force_reset)
        self._setup_task(latent_env)

    def set_random_seed(self, seed: int | None = None) -> None:
        super().set_random_seed(seed)
        if seed is not None and self._task is not None:
            self._task.rollout_env.reset(seed=seed)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_task"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    # -- one update ----------------------------------------------------------------------
    def _sample_start_states(self, m: int) -> np.ndarray:
        """m start states from nu: fresh starts with probability ``reset_prob`` (always while
        no state was visited yet), else visited states."""
        task = self._task
        fresh = (np.random.random(m) < self.reset_prob) | (task.visited.size == 0)
        states = np.empty((m, task.visited.states.shape[1]))
        if fresh.any():
            task.rollout_env.reset()
            states[fresh] = task.rollout_env.get_state()[: fresh.sum()]
        if not fresh.all():
            states[~fresh] = task.visited.sample(int((~fresh).sum()))
        return states

    @th.no_grad()
    def collect_lookahead_returns(
        self, start_states: np.ndarray, latents: th.Tensor, callback: BaseCallback
    ) -> th.Tensor | None:
        """Roll out pi_z of every latent from its start state for ``lookahead_horizon`` steps, in one batch.

        Adds the steps to ``num_timesteps``, calls the callback once per env step, and stores
        the states reached at one step drawn uniformly in [1, n] in D_online (a uniform subsample
        of the visited states).

        :param start_states: ``[m, state_size]``.
        :param latents: ``[m, k, d]`` raw latents (projected here).
        :return: the lookahead returns ``[m, k]``, or ``None`` if the callback stopped training.
        """
        task, bfm = self._task, self._task.bfm
        m, k, d = latents.shape
        n_envs = m * k
        z = bfm.project_z(latents.reshape(n_envs, d))
        obs, _ = task.rollout_env.reset(options={"state": np.repeat(start_states, k, axis=0)})
        returns = np.zeros(n_envs)
        discount = 1.0
        store_step = np.random.randint(1, self.lookahead_horizon + 1)
        device = bfm.device
        for step in range(1, self.lookahead_horizon + 1):
            # inference_mode rather than no_grad: no autograd version or view tracking on this
            # small batched forward, the largest cost of a step.
            with th.inference_mode():
                action = task.act(th.from_numpy(obs).to(device), z).cpu().numpy()
            obs, reward, _, _, _ = task.rollout_env.step(action)
            returns += discount * reward
            discount *= task.gamma
            if step == store_step:
                task.visited.add(task.rollout_env.get_state())
            self.num_timesteps += n_envs
            for _ in range(n_envs):
                if not callback.on_step():
                    return None
        returns = th.as_tensor(returns, dtype=th.float32)
        if self.bootstrap:
            value = bfm.q_value(obs, bfm.act(obs, z, deterministic=True), z, task.w_r).cpu()
            returns += discount * value
        return returns.reshape(m, k).to(self.device)

    def update_from_returns(self, latents: th.Tensor, returns: th.Tensor) -> bool:
        """One gradient step of the Gaussian on the RLOO estimate, then mu back to the sphere.

        A non-finite return or gradient skips the step, and a step that makes mu or sigma
        non-finite is rolled back (parameters and optimiser state): mu and sigma keep their
        values, and the update is counted in ``skipped_updates`` (a warning after
        :attr:`warn_after_skips` in a row).

        :param latents: ``[m, k, d]`` raw latents drawn from the policy.
        :param returns: ``[m, k]`` their returns.
        :return: whether the step was taken.
        """
        policy = self.policy
        grad_mean, grad_log_std = rloo_gradient(returns, latents, policy.mu.detach(), policy.log_std.detach())
        if not (th.isfinite(returns).all() and th.isfinite(grad_mean).all() and th.isfinite(grad_log_std).all()):
            return self._skip_update("a return or the gradient is not finite")
        before = (policy.mu.detach().clone(), policy.log_std.detach().clone(), copy.deepcopy(policy.optimizer.state_dict()))
        policy.optimizer.zero_grad()
        policy.mu.grad = -grad_mean
        if policy.learn_std:
            policy.log_std.grad = -grad_log_std
        policy.optimizer.step()
        with th.no_grad():
            policy.mu.copy_(project_to_sphere(policy.mu))
            if not (th.isfinite(policy.mu).all() and th.isfinite(policy.log_std).all()):
                policy.mu.copy_(before[0])
                policy.log_std.copy_(before[1])
                policy.optimizer.load_state_dict(before[2])
                return self._skip_update("the step made mu or sigma non-finite (rolled back)")
        self._skipped_in_a_row = 0
        return True

    #: Updates skipped in a row after which a warning is issued (besides ``lola/skipped_updates``).
    warn_after_skips = 10

    def _skip_update(self, why: str) -> bool:
        """Count a skipped update (``why``: its cause); warn when :attr:`warn_after_skips` were skipped in a row."""
        self.skipped_updates += 1
        self._skipped_in_a_row += 1
        if self._skipped_in_a_row == self.warn_after_skips:
            warnings.warn(
                f"LoLA: the last {self._skipped_in_a_row} updates were skipped ({why}): mu has not moved; "
                f"check learning_rate ({self.lr_schedule(self._current_progress_remaining)}), gamma and the env's rewards",
                stacklevel=3,
            )
        return False

    def _do_one_update(self, callback: BaseCallback) -> bool:
        """Sample, roll out and step once (Algorithm "LoLA", one gradient step); ``False`` when a callback stopped training."""
        m = self.n_trajectories // self.n_latents_per_state
        self._update_learning_rate(self.policy.optimizer)
        latents = self.policy.sample_latents(m, self.n_latents_per_state)
        callback.on_rollout_start()
        returns = self.collect_lookahead_returns(self._sample_start_states(m), latents, callback)
        if returns is None:
            return False
        callback.on_rollout_end()
        if self.update_from_returns(latents, returns):
            self._n_updates += 1
        finite = returns[th.isfinite(returns)]
        if len(finite):
            self.logger.record("lola/lookahead_return_mean", finite.mean().item())
            if len(finite) == returns.numel():
                self.logger.record("lola/rloo_advantage_std", rloo_advantages(returns).std().item())
        self.logger.record("lola/skipped_updates", self.skipped_updates)
        self.logger.record("lola/sigma_mean", self.policy.std.mean().item())
        mu = self.policy.mu.detach()
        self.logger.record("adaptation/cos_sim_zr", th.nn.functional.cosine_similarity(mu, self._task.z_r, dim=0).item())
        self.logger.record("adaptation/z_norm", mu.norm().item())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/learning_rate", self.lr_schedule(self._current_progress_remaining))
        return True

    # -- SB3 entry points ----------------------------------------------------------------
    def dump_logs(self) -> None:
        """Write the time statistics and the last update's records."""
        time_elapsed = max((time.time_ns() - self.start_time) / 1e9, sys.float_info.epsilon)
        fps = int((self.num_timesteps - self._num_timesteps_at_start) / time_elapsed)
        self.logger.record("time/fps", fps)
        self.logger.record("time/time_elapsed", int(time_elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(step=self.num_timesteps)

    def learn(
        self: SelfLoLA,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "LoLA",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfLoLA:
        """Adapt for ``total_timesteps`` env steps (rounded up to whole updates of
        ``n_trajectories * lookahead_horizon`` steps).

        :param total_timesteps: env steps, all rollouts counted.
        :param callback: callback(s) called at every env step.
        :param log_interval: updates between two log dumps.
        :param tb_log_name: the name of the run for TensorBoard logging.
        :param reset_num_timesteps: whether to reset the timestep counter.
        :param progress_bar: display a progress bar using tqdm and rich.
        :return: the trained model.
        """
        if self._task is None:
            raise ValueError("this LoLA model has no env: pass one to LoLA.load(path, env=...) or call set_env()")
        total_timesteps = check_total_timesteps("LoLA", total_timesteps)
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        callback.on_training_start(locals(), globals())
        updates = 0
        while self.num_timesteps < total_timesteps:
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            if not self._do_one_update(callback):
                break
            updates += 1
            if log_interval is not None and updates % log_interval == 0:
                self.dump_logs()
        callback.on_training_end()
        return self
