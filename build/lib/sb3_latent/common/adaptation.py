"""What ReLA and the TD3 baselines share: the frozen BFM, the zero-shot start, the warm start, saving.

Which env they act on: the **task env**, with env actions. Accepted ``env`` arguments:

- a task env or id (``sb3_latent/<domain>-<task>-v0``) or a VecEnv of task envs, with
  ``bfm`` a :class:`~sb3_latent.bfm.BaseBFM`, a checkpoint folder, a shipped model's name, or
  ``None`` for the shipped model of the domain (:func:`~sb3_latent.bfm.pretrained.resolve_bfm`);
- a :class:`~sb3_latent.latent_env.BFMLatentEnv` (or a latent id ``...-latent-v0``): its task
  env is used, with its BFM and its z_r / w_r (``bfm`` must then be ``None`` or that same model).

Saving: the zip holds what adaptation trained, z_r, w_r, the path (or shipped name) of the BFM
checkpoint and a SHA-256 fingerprint of its weights -- not the BFM's weights, which would copy
a large frozen model into every save. ``load(path)`` reloads the BFM from the recorded
checkpoint; pass ``bfm=`` (or a latent env as ``env``) for a model built in memory or moved
elsewhere. A BFM whose weights do not match the fingerprint is refused.
"""

from __future__ import annotations

import io
import os
import pathlib
import warnings
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.common.vec_env import VecEnv
from torch.nn import functional as F

from sb3_latent.arguments import check_argument_types, check_learning_rate, check_seed, check_total_timesteps
from sb3_latent.bfm.base import BaseBFM
from sb3_latent.bfm.checkpoint import CheckpointError, checked_fingerprint
from sb3_latent.bfm.pretrained import resolve_bfm
from sb3_latent.bfm.zero_shot import task_reward_weights
from sb3_latent.common.policies import bfm_actor_kwargs
from sb3_latent.envs.dmc_env import REWARD_KWARGS, reward_kwargs
from sb3_latent.envs.suite import parse_env_id
from sb3_latent.latent_env import BFMLatentEnv, changing_wrappers
from sb3_latent.serialization import PickleFreeOffPolicyMixin

SelfBFMAlgorithm = TypeVar("SelfBFMAlgorithm", bound="BFMAdaptationMixin")
BFMArg = BaseBFM | str | os.PathLike | None
Z_INITS = ("zero_shot", "random")


def _find_latent_env(env: Any) -> BFMLatentEnv | None:
    """The :class:`BFMLatentEnv` in a wrapper chain, or None."""
    while isinstance(env, gym.Wrapper):
        env = env.env
    return env if isinstance(env, BFMLatentEnv) else None


def split_env(env: GymEnv | str | None) -> tuple[GymEnv | str | None, BaseBFM | None, BFMLatentEnv | None]:
    """Turn ReLA's ``env`` argument into ``(task env for SB3, BFM of a latent env, latent env)``.

    A latent id or latent env is unwrapped to its task env; anything else is returned as is.
    """
    if isinstance(env, str) and env.endswith("-latent-v0"):
        env = gym.make(env)
    if isinstance(env, VecEnv):
        if any(isinstance(sub_env, BFMLatentEnv) for sub_env in env.get_attr("unwrapped")):
            raise ValueError(
                "a VecEnv of latent envs: ReLA and the TD3 baselines act on the task env with env actions; "
                "pass the task env (e.g. 'sb3_latent/pointmass_maze-reach_top_left-v0') and bfm=..."
            )
        return env, None, None
    if env is None or isinstance(env, str):
        return env, None, None
    latent = _find_latent_env(env)
    if latent is None:
        return env, None, None
    wrappers = changing_wrappers(env)
    if wrappers:
        raise ValueError(
            f"the latent env is wrapped in {wrappers}: ReLA and the TD3 baselines step its task env, which would bypass them; "
            "wrap the task env instead (e.g. BFMLatentEnv(wrapper(gym.make(task_id))))"
        )
    return latent.task_env, latent.bfm, latent


def task_of(env: GymEnv | str) -> tuple[str, dict[str, Any]]:
    """The task of a task env, its id or a VecEnv: its id and the arguments that change its
    reward (:func:`~sb3_latent.envs.reward_kwargs`). Every copy of a VecEnv must have the same:
    z_r and w_r are one task's."""
    if isinstance(env, str):
        return env, {}
    if not isinstance(env, VecEnv):
        if env.spec is None:
            raise ValueError("the env has no spec id: pass the task's id, e.g. 'sb3_latent/pointmass_maze-reach_top_left-v0'")
        return env.spec.id, reward_kwargs(env)
    specs = env.get_attr("spec")
    try:
        kwargs = [{k: v for k, v in task_kwargs.items() if k in REWARD_KWARGS} for task_kwargs in env.get_attr("task_kwargs")]
    except AttributeError:  # not DMC task envs (HumEnv): no reward arguments
        kwargs = [{}] * env.num_envs
    if any(spec is None for spec in specs):
        raise ValueError("a copy of the VecEnv has no spec id: build it from a task id, e.g. with make_vec_env(task_id)")
    tasks = [(spec.id, kw) for spec, kw in zip(specs, kwargs, strict=True)]
    for i, task in enumerate(tasks):
        if task != tasks[0]:
            raise ValueError(
                f"the VecEnv mixes tasks: copy 0 is {_describe(*tasks[0])}, copy {i} is {_describe(*task)}; "
                "the zero-shot latent z_r and the reward weights w_r are one task's"
            )
    return tasks[0]


def _describe(task_id: str, kwargs: dict[str, Any]) -> str:
    return task_id + (f" ({', '.join(f'{k}={v!r}' for k, v in sorted(kwargs.items()))})" if kwargs else "")


class CheckedTD3Mixin(PickleFreeOffPolicyMixin):
    """SB3's TD3 with its hyperparameters checked when the model is set up (for a model being
    loaded as for a new one: SB3 checks none of them) and a learning-rate schedule checked at
    every update; saved and loaded without pickles (:class:`~sb3_latent.serialization.PickleFreeOffPolicyMixin`)."""

    def _check_hyperparameters(self) -> None:
        """Refuse TD3 values that would silently break adaptation (SB3 checks none of them);
        run by :meth:`_setup_model`."""
        owner = type(self).__name__
        check_seed(owner, self.seed)  # type: ignore[attr-defined]
        gamma, tau = self.gamma, self.tau  # type: ignore[attr-defined]
        check_argument_types(
            owner,
            ints={name: getattr(self, name) for name in ("buffer_size", "batch_size", "policy_delay")},
            numbers={"gamma": gamma, "tau": tau, "target_policy_noise": self.target_policy_noise},  # type: ignore[attr-defined]
        )
        if not 0.0 < gamma <= 1.0:  # also refuses NaN
            raise ValueError(f"{owner}: gamma={gamma!r}: expected a discount in (0, 1]")
        if not 0.0 < tau <= 1.0:
            raise ValueError(f"{owner}: tau={tau!r}: expected a soft-update rate in (0, 1]")
        for name in ("buffer_size", "batch_size", "policy_delay"):
            if getattr(self, name) < 1:
                raise ValueError(f"{owner}: {name}={getattr(self, name)!r}: expected >= 1")
        for name in ("target_policy_noise", "target_noise_clip"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{owner}: {name}={value!r}: expected a finite value >= 0")
        train_freq = self.train_freq  # type: ignore[attr-defined]
        frequency = train_freq[0] if isinstance(train_freq, tuple) else train_freq  # an int, (n, unit) or SB3's TrainFreq
        if isinstance(frequency, int | np.integer) and not isinstance(frequency, bool) and frequency < 1:
            raise ValueError(f"{owner}: train_freq={train_freq!r}: expected at least 1 step or episode between updates")
        gradient_steps = self.gradient_steps  # type: ignore[attr-defined]
        if isinstance(gradient_steps, int | np.integer) and (gradient_steps == 0 or gradient_steps < -1):
            raise ValueError(f"{owner}: gradient_steps={gradient_steps!r}: expected >= 1, or -1 (as many as steps collected)")

    def _update_learning_rate(self, optimizers: Any) -> None:
        """SB3's, refusing a schedule that gives a negative or non-finite rate (it would be followed)."""
        progress = self._current_progress_remaining  # type: ignore[attr-defined]
        check_learning_rate(type(self).__name__, self.lr_schedule(progress), progress)  # type: ignore[attr-defined]
        super()._update_learning_rate(optimizers)  # type: ignore[misc]

    def _setup_model(self) -> None:
        self._check_hyperparameters()
        super()._setup_model()  # type: ignore[misc]

    def _setup_learn(self, total_timesteps: int, *args: Any, **kwargs: Any) -> tuple[int, Any]:
        """SB3's, refusing a ``total_timesteps`` that is not a whole number >= 0."""
        total_timesteps = check_total_timesteps(type(self).__name__, total_timesteps)
        return super()._setup_learn(total_timesteps, *args, **kwargs)  # type: ignore[misc]


class BFMAdaptationMixin(CheckedTD3Mixin):
    """What ReLA and the TD3 baselines share on top of SB3's off-policy machinery:

    - resolving the frozen BFM (object, checkpoint path, latent env, or the shipped default),
      freezing it, checking it against the env, and the zero-shot vectors z_r, w_r;
    - the warm start (WSRL): the first ``warm_start_steps`` transitions are collected by the
      initial policy, frozen (no gradient step before SB3's ``learning_starts``, which is set
      to ``warm_start_steps``), never by SB3's uniform random actions;
    - save/load without the BFM's weights (see the module docstring) and the
      ``adaptation/*`` logger keys.

    Subclasses call :meth:`_prepare` before the SB3 constructor and implement :meth:`_init_policy`.
    """

    bfm: BFMArg
    bfm_source: str | None
    bfm_fingerprint: str | None
    z_init: str
    warm_start_steps: int
    policy: Any

    def _prepare(
        self, env: GymEnv | str | None, bfm: BFMArg, latent: BFMLatentEnv | None, z_init: str, warm_start_steps: int
    ) -> None:
        """Set the BFM-side attributes before SB3's constructor; for a new model (``env`` given)
        resolve the BFM now and compute z_r, w_r from the task reward."""
        if z_init not in Z_INITS:
            raise ValueError(f"z_init={z_init!r}: expected one of {Z_INITS}")
        check_argument_types(type(self).__name__, ints={"warm_start_steps": warm_start_steps})
        if warm_start_steps < 0:
            raise ValueError(f"warm_start_steps={warm_start_steps}: expected >= 0")
        if latent is not None and bfm is not None and bfm is not latent.bfm:
            raise ValueError("env is a BFMLatentEnv with its own BFM: do not pass another `bfm`")
        self.bfm, self.bfm_source, self.bfm_fingerprint = (
            bfm if bfm is not None else (latent.bfm if latent else None),
            None,
            None,
        )
        if latent is not None:
            self.bfm_source = latent.bfm_path
        self.z_init, self.warm_start_steps = z_init, warm_start_steps
        #: Steps not stored in the replay buffer for a non-finite observation, action or reward.
        self.nonfinite_dropped_transitions = 0
        self._zero_shot: tuple[th.Tensor, th.Tensor] | None = None
        self.adapted_task: list[Any] | None = None
        if env is None:
            return
        task_id, task_kwargs = task_of(env)
        #: The task this model adapts to: its id and reward arguments (saved; a model loaded on another task is refused).
        self.adapted_task = [task_id, task_kwargs]
        self._resolve_bfm(domain=parse_env_id(task_id)[0])
        assert isinstance(self.bfm, BaseBFM)
        if latent is not None:
            w_r = th.as_tensor(np.asarray(latent.w_r), dtype=th.float32)
            z_r = th.as_tensor(np.asarray(latent.z_r), dtype=th.float32)
        else:
            with th.no_grad():
                w_r = task_reward_weights(self.bfm, task_id, task_kwargs).float().cpu()
                z_r = self.bfm.project_z(w_r).cpu()
        self._zero_shot = (z_r, w_r)

    def _resolve_bfm(self, domain: str | None = None) -> BaseBFM:
        """Turn ``self.bfm`` (object, path, shipped name, or None) into the frozen model
        (:func:`~sb3_latent.bfm.pretrained.resolve_bfm`); on load, check it against the saved fingerprint."""
        bfm = self.bfm
        if isinstance(bfm, BaseBFM):
            pass
        elif bfm is None and self.bfm_source is not None:
            try:
                bfm, self.bfm_source = resolve_bfm(self.bfm_source)
            except CheckpointError as error:
                raise CheckpointError(
                    f"{error}. This model was adapted on that BFM: pass it as load(..., bfm=<model or folder>)"
                ) from error
        elif bfm is None and domain is None:
            raise ValueError(
                f"{type(self).__name__} was saved with a BFM built in memory (no checkpoint path recorded): "
                "pass it to load(..., bfm=...), or a BFMLatentEnv as env"
            )
        else:
            bfm, self.bfm_source = resolve_bfm(bfm, domain)
        bfm.eval().requires_grad_(False)
        self.bfm, self.bfm_fingerprint = bfm, checked_fingerprint(bfm, self.bfm_fingerprint, repr(self.bfm_source))
        return bfm

    def _check_task(self, env: GymEnv | None) -> None:
        """Refuse an env of another task than the one this model adapted to (its z_r and w_r)."""
        if env is None or self.adapted_task is None:
            return
        task = list(task_of(env))
        if task != list(self.adapted_task):
            raise ValueError(
                f"{type(self).__name__} adapted to {_describe(*self.adapted_task)} (its z_r and reward weights w_r); "
                f"the env is {_describe(*task)}. Start a new model for that task"
            )

    def _setup_model(self) -> None:
        self._check_task(self.env)  # type: ignore[attr-defined]
        bfm = self._resolve_bfm()
        self.policy_kwargs = {**bfm_actor_kwargs(bfm), **self.policy_kwargs}
        super()._setup_model()  # type: ignore[misc]
        bfm.to(self.device)  # type: ignore[attr-defined]
        bfm.check_spaces(self.observation_space, self.action_space, source=self.bfm_source or type(bfm).__name__)  # type: ignore[attr-defined]
        if self._zero_shot is not None:
            z_r, w_r = (v.to(self.device) for v in self._zero_shot)  # type: ignore[attr-defined]
            z_init = z_r if self.z_init == "zero_shot" else bfm.sample_z(1).reshape(-1).to(self.device)  # type: ignore[attr-defined]
            self._init_policy(bfm, z_r, w_r, z_init)
        else:
            self._attach_policy(bfm)

    def _init_policy(self, bfm: BaseBFM, z_r: th.Tensor, w_r: th.Tensor, z_init: th.Tensor) -> None:
        """Start the policy at z_init (z_r, or random for no-I) for the task (z_r, w_r)."""
        raise NotImplementedError

    def _attach_policy(self, bfm: BaseBFM) -> None:
        """Give a policy being loaded its frozen BFM (its weights come from the saved state_dict)."""

    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        """Warm start (WSRL): before ``learning_starts`` (= ``warm_start_steps``) SB3 would draw
        uniform random actions; here the steps are always taken by the policy plus the
        exploration noise. No gradient step happens before ``learning_starts``, so during the
        warm start that policy is the frozen initial one (pi_{z_r})."""
        return super()._sample_action(0, action_noise, n_envs)  # type: ignore[misc]

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: Any,
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """SB3's, except that a step whose observations, actions or rewards are not all finite
        is not stored (one non-finite reward would skip the critic step of every batch that
        samples it): it is counted and warned about."""
        normalizer = self._vec_normalize_env  # type: ignore[attr-defined]
        if normalizer is not None:
            arrays = [self._last_original_obs, normalizer.get_original_obs(), normalizer.get_original_reward()]
        else:
            arrays = [self._last_obs, new_obs, reward]
        arrays += [buffer_action, *(info.get("terminal_observation") for info in infos)]
        if all(np.isfinite(np.asarray(array, dtype=np.float64)).all() for array in arrays if array is not None):
            super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)  # type: ignore[misc]
            return
        self.nonfinite_dropped_transitions += 1
        overflow = ""
        if np.isinf(reward).any():
            overflow = " (SB3's VecEnv stores rewards in float32: one beyond 3.4e38 arrives as inf)"
        warnings.warn(
            f"{type(self).__name__}: a step with a non-finite observation, action or reward (rewards "
            f"{np.asarray(reward).tolist()}{overflow}) is not stored in the replay buffer "
            f"({self.nonfinite_dropped_transitions} so far)",
            stacklevel=2,
        )
        self._last_obs = new_obs  # what SB3's _store_transition leaves behind, without the transition
        if normalizer is not None:
            self._last_original_obs = normalizer.get_original_obs()

    def collect_rollouts(self, *args: Any, **kwargs: Any) -> Any:
        """SB3's; an empty replay buffer once updates are due (every step so far dropped as
        non-finite) is a ``FloatingPointError`` rather than SB3's crash on sampling it."""
        rollout = super().collect_rollouts(*args, **kwargs)  # type: ignore[misc]
        buffer = self.replay_buffer  # type: ignore[attr-defined]
        if buffer.size() == 0 and self.nonfinite_dropped_transitions and self.num_timesteps > self.learning_starts:  # type: ignore[attr-defined]
            raise FloatingPointError(
                f"{type(self).__name__}: every step so far ({self.nonfinite_dropped_transitions}) had a non-finite "
                "observation, action or reward: the replay buffer is empty when updates are due, nothing to learn from"
            )
        return rollout

    def _record_adaptation(self) -> None:
        """``adaptation/cos_sim_zr`` (cosine of the acting latent z to z_r), ``adaptation/z_norm``
        and ``train/nonfinite_dropped_transitions``."""
        self.logger.record("train/nonfinite_dropped_transitions", self.nonfinite_dropped_transitions)
        z, z_r = self.policy.actor.z.detach(), self.policy.z_r
        self.logger.record("adaptation/cos_sim_zr", F.cosine_similarity(z, z_r, dim=0).item())  # type: ignore[attr-defined]
        self.logger.record("adaptation/z_norm", z.norm().item())  # type: ignore[attr-defined]

    @property
    def z(self) -> np.ndarray:
        """The latent the policy acts with."""
        return self.policy.actor.z.detach().cpu().numpy().copy()

    @property
    def z_r(self) -> np.ndarray:
        """The zero-shot latent of the task, on the sqrt(d) sphere."""
        return self.policy.z_r.cpu().numpy().copy()

    def _excluded_save_params(self) -> list[str]:
        return super()._excluded_save_params() + ["bfm", "_zero_shot"]  # type: ignore[misc]

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """Accepts a BFMLatentEnv too (its task env is used)."""
        task_env, _, _ = split_env(env)
        self._check_task(task_env)
        super().set_env(task_env, force_reset)  # type: ignore[misc]

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfBFMAlgorithm],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | str | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfBFMAlgorithm:
        """SB3's ``load``; ``env`` may be a BFMLatentEnv (its task env and BFM are used), and
        ``bfm=`` gives the frozen model when the recorded checkpoint is not available."""
        task_env, latent_bfm, _ = split_env(env)
        if isinstance(task_env, str):
            task_env = gym.make(task_env)
        if latent_bfm is not None:
            kwargs.setdefault("bfm", latent_bfm)
        return super().load(
            path,
            env=task_env,
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            **kwargs,
        )  # type: ignore[misc]
