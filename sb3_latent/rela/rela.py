"""ReLA: Residual Latent Adaptation (paper Section 3.1, Algorithm 1), a subclass of SB3's TD3.

Which env ReLA acts on: the **task env**, with env actions. The replay buffer stores the
executed env actions, exploration noise is SB3's ``action_noise`` in action space (paper
Algorithm 1: a_t = pi_z(s_t) + eps), and the policy's action is pi_z(s) of the frozen BFM.
Accepted ``env`` arguments:

- a task env or id (``sb3_latent/<domain>-<task>-v0``) or a VecEnv of task envs, with
  ``bfm`` a :class:`~sb3_latent.bfm.BaseBFM`, a checkpoint folder, or ``None`` for the shipped
  model of the domain;
- a :class:`~sb3_latent.latent_env.BFMLatentEnv` (or a latent id ``...-latent-v0``): ReLA
  unwraps its task env and takes its BFM and its z_r / w_r (``bfm`` must then be ``None`` or
  that same model). The latent env's own ``action_noise`` is not used: pass ``action_noise``.
  The task env is stepped with its own wrappers; wrappers around the latent env, which
  would be bypassed, are refused unless they change nothing
  (:data:`~sb3_latent.latent_env.NEUTRAL_WRAPPERS`).

A transition with a non-finite observation, action or reward is not stored in the replay
buffer (a warning, and the count ``train/nonfinite_dropped_transitions``).

Saving: the zip holds the latent z (or the actor copy), the critics, z_r, w_r, the path (or
shipped name) of the BFM checkpoint and a SHA-256 fingerprint of its weights -- not the BFM's
weights, which would copy a large frozen model into every save. ``ReLA.load(path)`` reloads
the BFM from the recorded checkpoint; pass ``bfm=`` (or a latent env as ``env``) for a model
built in memory or moved elsewhere. A BFM whose weights do not match the fingerprint is refused.
"""

from __future__ import annotations

import io
import os
import pathlib
import warnings
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import TD3
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.vec_env import VecEnv
from torch.nn import functional as F

from sb3_latent.arguments import check_argument_types
from sb3_latent.bfm.base import BaseBFM, CheckpointError, checked_fingerprint, load_bfm
from sb3_latent.bfm.nn import project_to_cap
from sb3_latent.bfm.pretrained import bfm_folder, default_pretrained_name, load_pretrained
from sb3_latent.bfm.zero_shot import task_reward_weights
from sb3_latent.envs.suite import parse_env_id
from sb3_latent.latent_env import BFMLatentEnv, changing_wrappers
from sb3_latent.rela.buffers import BaseValueReplayBuffer
from sb3_latent.rela.policies import ResidualLatentPolicy, bfm_actor_kwargs
from sb3_latent.serialization import PickleFreeSaveMixin, load_replay_buffer, save_replay_buffer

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


def _task_id(env: GymEnv | str) -> str:
    if isinstance(env, str):
        return env
    spec = env.get_attr("spec", [0])[0] if isinstance(env, VecEnv) else env.spec
    if spec is None:
        raise ValueError("the env has no spec id: pass the task's id, e.g. 'sb3_latent/pointmass_maze-reach_top_left-v0'")
    return spec.id


class BFMAdaptationMixin(PickleFreeSaveMixin):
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

    def _prepare(self, env: GymEnv | str | None, bfm: BFMArg, latent: BFMLatentEnv | None, z_init: str, warm_start_steps: int) -> None:
        """Set the BFM-side attributes before SB3's constructor; for a new model (``env`` given)
        resolve the BFM now and compute z_r, w_r from the task reward."""
        if z_init not in Z_INITS:
            raise ValueError(f"z_init={z_init!r}: expected one of {Z_INITS}")
        check_argument_types(type(self).__name__, ints={"warm_start_steps": warm_start_steps})
        if warm_start_steps < 0:
            raise ValueError(f"warm_start_steps={warm_start_steps}: expected >= 0")
        if latent is not None and bfm is not None and bfm is not latent.bfm:
            raise ValueError("env is a BFMLatentEnv with its own BFM: do not pass another `bfm`")
        self.bfm, self.bfm_source, self.bfm_fingerprint = bfm if bfm is not None else (latent.bfm if latent else None), None, None
        if latent is not None:
            self.bfm_source = latent.bfm_path
        self.z_init, self.warm_start_steps = z_init, warm_start_steps
        #: Steps not stored in the replay buffer for a non-finite observation, action or reward.
        self.nonfinite_dropped_transitions = 0
        self._zero_shot: tuple[th.Tensor, th.Tensor] | None = None
        if env is None:
            return
        task_id = _task_id(env)
        self._resolve_bfm(domain=parse_env_id(task_id)[0])
        assert isinstance(self.bfm, BaseBFM)
        if latent is not None:
            w_r = th.as_tensor(np.asarray(latent.w_r), dtype=th.float32)
            z_r = th.as_tensor(np.asarray(latent.z_r), dtype=th.float32)
        else:
            with th.no_grad():
                w_r = task_reward_weights(self.bfm, task_id).float().cpu()
                z_r = self.bfm.project_z(w_r).cpu()
        self._zero_shot = (z_r, w_r)

    def _resolve_bfm(self, domain: str | None = None) -> BaseBFM:
        """Turn ``self.bfm`` (object, path, shipped name, or None) into the frozen model; on load, check it
        against the saved fingerprint."""
        bfm = self.bfm
        if isinstance(bfm, (str, os.PathLike)):
            folder = bfm_folder(bfm)
            # A shipped model (bfm_folder found it by name) is recorded by name, a folder by its
            # absolute path: load() then works from any working directory.
            self.bfm_source = str(bfm) if folder != pathlib.Path(bfm) else str(folder.resolve())
            bfm = load_bfm(folder)
        elif bfm is None:
            if self.bfm_source is not None:
                try:
                    bfm = load_bfm(bfm_folder(self.bfm_source))
                except CheckpointError as error:
                    raise CheckpointError(f"{error}. This model was adapted on that BFM: pass it as load(..., bfm=<model or folder>)") from error
            elif domain is not None:
                self.bfm_source = default_pretrained_name(domain)
                bfm = load_pretrained(self.bfm_source)
            else:
                raise ValueError(
                    f"{type(self).__name__} was saved with a BFM built in memory (no checkpoint path recorded): "
                    "pass it to load(..., bfm=...), or a BFMLatentEnv as env"
                )
        if not isinstance(bfm, BaseBFM):
            raise TypeError(f"bfm must be a BaseBFM, a checkpoint folder, a shipped model's name or None, got {type(bfm).__name__}")
        bfm.eval().requires_grad_(False)
        self.bfm, self.bfm_fingerprint = bfm, checked_fingerprint(bfm, self.bfm_fingerprint, repr(self.bfm_source))
        return bfm

    def _setup_model(self) -> None:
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

    def _sample_action(self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Warm start (WSRL): before ``learning_starts`` (= ``warm_start_steps``) SB3 would draw
        uniform random actions; here the steps are always taken by the policy plus the
        exploration noise. No gradient step happens before ``learning_starts``, so during the
        warm start that policy is the frozen initial one (pi_{z_r})."""
        return super()._sample_action(0, action_noise, n_envs)  # type: ignore[misc]

    def _store_transition(
        self, replay_buffer: ReplayBuffer, buffer_action: np.ndarray, new_obs: Any, reward: np.ndarray, dones: np.ndarray,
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
        warnings.warn(
            f"{type(self).__name__}: a step with a non-finite observation, action or reward (rewards "
            f"{np.asarray(reward).tolist()}) is not stored in the replay buffer ({self.nonfinite_dropped_transitions} so far)",
            stacklevel=2,
        )
        self._last_obs = new_obs  # what SB3's _store_transition leaves behind, without the transition
        if normalizer is not None:
            self._last_original_obs = normalizer.get_original_obs()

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
        # SB3's TD3 gathers the actor's and critic's "running_" buffers (batch-norm statistics,
        # e.g. a Meta Motivo actor's frozen normaliser) into lists that _setup_model rebuilds.
        batch_norm_lists = [f"{net}_batch_norm_stats{suffix}" for net in ("actor", "critic") for suffix in ("", "_target")]
        return super()._excluded_save_params() + ["bfm", "_zero_shot", *batch_norm_lists]  # type: ignore[misc]

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """The replay buffer as an ``.npz`` (arrays and a JSON header), not SB3's pickle."""
        assert self.replay_buffer is not None, "The replay buffer is not defined"  # type: ignore[attr-defined]
        save_replay_buffer(self.replay_buffer, path)  # type: ignore[attr-defined]

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """Load a buffer written by :meth:`save_replay_buffer` (``truncate_last_traj`` concerns
        SB3's HER buffers only, which these algorithms do not use)."""
        self.replay_buffer = load_replay_buffer(path, self.observation_space, self.action_space, self.device, self.n_envs)  # type: ignore[attr-defined]

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """Accepts a BFMLatentEnv too (its task env is used)."""
        task_env, _, _ = split_env(env)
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
        return super().load(path, env=task_env, device=device, custom_objects=custom_objects, print_system_info=print_system_info, force_reset=force_reset, **kwargs)  # type: ignore[misc]


class ReLA(BFMAdaptationMixin, TD3):
    """Residual Latent Adaptation (paper Section 3.1, Algorithm 1).

    Every env step, ``gradient_steps`` updates (UTD ratio = ``gradient_steps / train_freq``):

    - critic: TD on Q(s, a) = psi(s, a, z_r)^T w_r + Q_res_k(s, a) (eq. (3), the psi term
      frozen) towards y = r + gamma (psi(s', pi_z(s'), z_r)^T w_r + min_k Q'_res_k(s', pi_z(s') + eps)),
      eps TD3's clipped target noise; psi(s, a, z_r)^T w_r comes cached from the replay buffer,
      and so do the state-only parts of pi_z(s') and psi(s', ., z_r) (see
      :mod:`sb3_latent.rela.buffers`);
    - every ``policy_delay`` updates, the actor step: gradient ascent on z only (eq. (4)) of
      E_s[psi(s, pi_z(s), z_r)^T w_r + Q_res_1(s, pi_z(s))], all BFM weights frozen, then z is
      projected back onto the sqrt(d) sphere; Polyak update of the residual targets. The
      expectation runs over the batch's next states s': pi_z(s') and psi(s', pi_z(s'), z_r)
      are then computed once, for the target and the actor step together.

    Variants (paper Table 5): ``z_init="random"`` (no-I), ``residual_critic=False`` (no-R, a
    2x1024 TD3 critic from scratch), ``warm_start_steps=5000`` (warm start), ``critic_warmup_steps``
    and ``trust_region_min_cos`` (two remedies for the early drop: see the parameters), ``adapt="actor"``
    (ReLA-a: train all weights of a copy of the BFM actor instead of z).

    A NaN/inf in a loss or a gradient is counted (``train/nonfinite_skipped_critic``,
    ``train/nonfinite_skipped_actor``) and that optimiser step skipped: z keeps its last good
    value, and no actor step follows a skipped critic step.

    :param policy: ``"BFMPolicy"`` (:class:`~sb3_latent.rela.policies.ResidualLatentPolicy`).
    :param env: the task env (or id, or VecEnv), or a BFMLatentEnv / latent id (see the module docstring).
    :param bfm: the frozen BFM: a model, a checkpoint folder, a shipped model's name (e.g.
        ``"pointmass_maze_hilp"``), or None (the latent env's model, else the default shipped
        model of the task's domain). Frozen in place (``requires_grad_(False)``).
    :param learning_rate: Adam learning rate of z (or the actor) and of the critic (paper: 1e-4).
    :param buffer_size: replay buffer size.
    :param warm_start_steps: steps collected by the frozen initial policy (pi_{z_r}, or pi_z at
        the random start latent with ``z_init="random"``) before any update (paper: 0 or 5000).
        Replaces SB3's ``learning_starts``: no uniform random actions.
    :param critic_warmup_steps: after the warm start, this many updates train the critic
        alone while z stays at its initial value, so the residual critic learns the zero-shot
        policy's own errors before the first z step (a candidate remedy for ReLA's early drop,
        which the paper leaves open; on the pointmass benchmark it did not remove the drop:
        ``benchmarks/results/adaptation_cpu/adaptation.md``).
    :param trust_region_min_cos: if set, after every z step z is projected onto the cap of
        the sphere where its cosine similarity to z_r is at least this value (a trust region on
        z, the second remedy tried for the early drop). Why: the frozen base critic
        psi(s, a, z_r)^T w_r is the value of pi_{z_r}, so its action-gradient is a trustworthy
        improvement direction only for policies close to pi_{z_r}. Only with ``adapt="z"``.
    :param batch_size: minibatch size.
    :param tau: Polyak rate of the critic targets.
    :param gamma: discount; default the BFM's, the only one consistent with psi^T w_r.
    :param train_freq: env steps between updates.
    :param gradient_steps: updates per ``train_freq`` (UTD ratio; paper sweep 1, 4, 8).
    :param action_noise: action-space exploration noise, e.g.
        ``NormalActionNoise(np.zeros(a), 0.2 * np.ones(a))`` (None: none).
    :param replay_buffer_class: SB3 replay buffer class; default
        :class:`~sb3_latent.rela.buffers.BaseValueReplayBuffer`, which stores the frozen base
        value psi(s, a, z_r)^T w_r of each transition and the state-only parts of pi_z(s')
        and psi(s', ., z_r) once (any other class: they are recomputed at every update, same
        maths).
    :param replay_buffer_kwargs: its keyword arguments (the default buffer's
        ``cache_next_state_parts=False`` trades the cache's memory, 4 KB per transition at the
        cpu preset, for recomputing those parts at every update).
    :param optimize_memory_usage: SB3's memory-efficient replay buffer.
    :param policy_delay: updates per actor step (actor update frequency; paper sweep 1, 4).
    :param target_policy_noise: std of TD3's target smoothing noise on pi_z(s').
    :param target_noise_clip: clip of that noise.
    :param z_init: ``"zero_shot"`` (z = z_r) or ``"random"`` (no-I: a latent from the prior).
    :param residual_critic: frozen psi^T w_r + residual 2x64 MLP (True) or a 2x1024 critic from scratch (no-R).
    :param adapt: ``"z"`` (ReLA) or ``"actor"`` (ReLA-a).
    :param stats_window_size: episodes averaged in the rollout logs.
    :param tensorboard_log: tensorboard folder.
    :param policy_kwargs: extra arguments of the policy (e.g. ``critic_arch``).
    :param verbose: verbosity.
    :param seed: seed of all generators (SB3's ``set_random_seed``).
    :param device: torch device.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"BFMPolicy": ResidualLatentPolicy}
    policy: ResidualLatentPolicy

    def __init__(
        self,
        policy: str | type[ResidualLatentPolicy],
        env: GymEnv | str | None,
        bfm: BFMArg = None,
        learning_rate: float | Schedule = 1e-4,
        buffer_size: int = 1_000_000,
        warm_start_steps: int = 0,
        critic_warmup_steps: int = 0,
        trust_region_min_cos: float | None = None,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float | None = None,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        policy_delay: int = 1,
        target_policy_noise: float = 0.2,
        target_noise_clip: float = 0.5,
        z_init: str = "zero_shot",
        residual_critic: bool = True,
        adapt: str = "z",
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        check_argument_types(
            type(self).__name__,
            ints={"buffer_size": buffer_size, "critic_warmup_steps": critic_warmup_steps, "batch_size": batch_size,
                  "gradient_steps": gradient_steps, "policy_delay": policy_delay},
            bools={"residual_critic": residual_critic, "optimize_memory_usage": optimize_memory_usage},
        )
        env, _, latent = split_env(env)
        self._prepare(env if _init_setup_model else None, bfm, latent, z_init, warm_start_steps)
        if gamma is None and isinstance(self.bfm, BaseBFM):
            gamma = float(self.bfm.config.discount)
        if critic_warmup_steps < 0:
            raise ValueError(f"critic_warmup_steps={critic_warmup_steps}: expected >= 0")
        self.critic_warmup_steps = critic_warmup_steps
        if trust_region_min_cos is not None:
            if adapt != "z":
                raise ValueError(f"trust_region_min_cos bounds the latent z: it needs adapt='z', got adapt={adapt!r}")
            if not -1.0 <= trust_region_min_cos <= 1.0:
                raise ValueError(f"trust_region_min_cos={trust_region_min_cos}: expected a cosine in [-1, 1]")
        self.trust_region_min_cos = trust_region_min_cos
        self._nonfinite_skips = {"critic": 0, "actor": 0}
        super().__init__(
            policy,
            env,  # type: ignore[arg-type]
            learning_rate,
            buffer_size,
            warm_start_steps,
            batch_size,
            tau,
            gamma,  # type: ignore[arg-type]  (None only while loading: the saved value replaces it)
            train_freq,
            gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class or BaseValueReplayBuffer,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            policy_delay=policy_delay,
            target_policy_noise=target_policy_noise,
            target_noise_clip=target_noise_clip,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs={"adapt": adapt, "residual_critic": residual_critic, **(policy_kwargs or {})},
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=_init_setup_model,
        )

    def _init_policy(self, bfm: BaseBFM, z_r: th.Tensor, w_r: th.Tensor, z_init: th.Tensor) -> None:
        self.policy.set_bfm(bfm)
        self.policy.init_adaptation(z_r, w_r, z_init)
        self._attach_replay_cache()

    def _attach_policy(self, bfm: BaseBFM) -> None:
        self.policy.set_bfm(bfm)
        self._attach_replay_cache()

    def _use_replay_cache(self) -> bool:
        # With VecNormalize the critic sees normalised observations: the base value and the
        # next-state parts are then computed at every update on those, as SB3 samples them.
        return self._vec_normalize_env is None

    def _attach_replay_cache(self) -> None:
        """Let a :class:`BaseValueReplayBuffer` cache psi(s, a, z_r)^T w_r of its transitions
        and the state-only parts of pi_z(s') and psi(s', ., z_r)."""
        buffer = getattr(self, "replay_buffer", None)
        if isinstance(buffer, BaseValueReplayBuffer):
            cached = self._use_replay_cache()
            buffer.set_cache_fns(
                self.policy.base_q if cached and self.policy.residual_critic else None,
                self.policy.next_state_parts if cached else None,
            )

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """The mixin's ``set_env``, then the replay cache is re-attached: a new env may add or
        drop a VecNormalize, which decides whether the cache may be used."""
        super().set_env(env, force_reset)
        self._attach_replay_cache()

    def load_replay_buffer(self, path: Any, truncate_last_traj: bool = True) -> None:
        """Load a buffer written by :meth:`save_replay_buffer`; the cached base values are
        recomputed with this model's BFM, z_r and w_r."""
        super().load_replay_buffer(path, truncate_last_traj)
        self._attach_replay_cache()

    def _optimizer_step(self, name: str, optimizer: th.optim.Optimizer, loss: th.Tensor) -> bool:
        """Backward and step, unless the loss or a gradient is NaN/inf: then count it, drop the
        gradients and leave the parameters (and the optimiser state) untouched."""
        optimizer.zero_grad()
        loss.backward()
        # One check (and one sync) for the loss and every gradient: a NaN/inf loss gives
        # non-finite gradients or is caught itself.
        grads = [p.grad for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
        finite = bool(th.isfinite(th.stack([loss.detach(), *th._foreach_norm(grads)])).all())
        if not finite:
            optimizer.zero_grad()
            self._nonfinite_skips[name] += 1
            return False
        optimizer.step()
        return True

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        policy, residual = self.policy, self.policy.residual_critic
        policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        actor_losses, critic_losses = [], []
        for _ in range(gradient_steps):
            self._n_updates += 1
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            discounts = data.discounts if data.discounts is not None else self.gamma
            # psi(s, a, z_r)^T w_r of the stored transitions, cached by BaseValueReplayBuffer.
            base_q = getattr(data, "base_values", None)
            # The state-only parts of pi_z(s') and psi(s', ., z_r), cached by the same buffer.
            parts = getattr(data, "next_state_parts", None) or {}

            delayed_step = self._n_updates % self.policy_delay == 0
            actor_step = delayed_step and self._n_updates > self.critic_warmup_steps
            # pi_z(s') and psi(s', pi_z(s'), z_r)^T w_r serve both the TD target (detached) and,
            # on actor steps, the actor loss over the batch's next states s' (visited states,
            # like s): one actor and one psi forward per update instead of two each.
            with th.set_grad_enabled(actor_step):
                if "actor" in parts:
                    next_actions = self.actor.forward_from_observation_part(parts["actor"])
                else:
                    next_actions = self.actor(data.next_observations)
                next_base = policy.base_q(data.next_observations, next_actions, parts.get("successor")) if residual else None
            with th.no_grad():
                if residual and base_q is None:
                    base_q = policy.base_q(data.observations, data.actions)
                noise = (th.randn_like(next_actions) * self.target_policy_noise).clamp(-self.target_noise_clip, self.target_noise_clip)
                smoothed = (next_actions.detach() + noise).clamp(-1, 1)
                next_q = th.cat(self.critic_target(data.next_observations, smoothed), dim=1).min(dim=1, keepdim=True).values
                if next_base is not None:
                    next_q = next_q + next_base.detach()
                target_q = data.rewards + (1 - data.dones) * discounts * next_q

            current_q = self.critic(data.observations, data.actions)
            if residual:
                current_q = tuple(base_q + q for q in current_q)
            critic_loss = sum(F.mse_loss(q, target_q) for q in current_q)
            assert isinstance(critic_loss, th.Tensor)
            critic_stepped = self._optimizer_step("critic", self.critic.optimizer, critic_loss)
            if critic_stepped:
                critic_losses.append(critic_loss.item())

            if actor_step and critic_stepped:  # never move z on a critic that could not learn from this batch
                # The actor's backward only needs d/da: no gradient for the critic's weights.
                for param in policy.critic_parameters:
                    param.requires_grad_(False)
                q = self.critic.q1_forward(data.next_observations, next_actions)
                if next_base is not None:
                    q = q + next_base
                actor_loss = -q.mean()
                for param in policy.critic_parameters:
                    param.requires_grad_(True)
                if self._optimizer_step("actor", self.actor.optimizer, actor_loss):
                    self.actor.after_step()
                    if self.trust_region_min_cos is not None:
                        with th.no_grad():
                            self.actor.z.copy_(project_to_cap(self.actor.z, policy.z_r, self.trust_region_min_cos))
                    actor_losses.append(actor_loss.item())
            if delayed_step:
                policy.critic_soft_update(self.tau)

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if actor_losses:
            self.logger.record("train/actor_loss", np.mean(actor_losses))
        if critic_losses:
            self.logger.record("train/critic_loss", np.mean(critic_losses))
        self.logger.record("train/nonfinite_skipped_critic", self._nonfinite_skips["critic"])
        self.logger.record("train/nonfinite_skipped_actor", self._nonfinite_skips["actor"])
        self._record_adaptation()

    @property
    def w_r(self) -> np.ndarray:
        """The task's reward weights (regression scale), used by the frozen base critic."""
        return self.policy.w_r.cpu().numpy().copy()

    def _excluded_save_params(self) -> list[str]:
        return super()._excluded_save_params() + ["_nonfinite_skips"]
