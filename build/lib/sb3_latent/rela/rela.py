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

Saving: the zip holds the latent z (or the actor copy), the critics, z_r, w_r, the path (or
shipped name) of the BFM checkpoint and a SHA-256 fingerprint of its weights -- not the BFM's
weights, which would copy a large frozen model into every save. ``ReLA.load(path)`` reloads
the BFM from the recorded checkpoint; pass ``bfm=`` (or a latent env as ``env``) for a model
built in memory or moved elsewhere. A BFM whose weights do not match the fingerprint is refused.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3 import TD3
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import explained_variance
from torch.nn import functional as F

from sb3_latent.arguments import check_argument_types
from sb3_latent.bfm.base import BaseBFM
from sb3_latent.bfm.nn import project_to_cap
from sb3_latent.common.adaptation import BFMAdaptationMixin, BFMArg, split_env
from sb3_latent.rela.buffers import BaseValueReplayBuffer
from sb3_latent.rela.policies import ResidualLatentPolicy
from sb3_latent.rela.state_parts import has_state_parts

#: What judges a z step with ``z_acceptance``: the full critic or its frozen base term (see :class:`ReLA`).
Z_ACCEPTANCE_MODES = ("full", "base")


def z_step_accepted(value_before: float, value_after: float, tol: float) -> bool:
    """The acceptance test of a z step (ReLA's ``z_acceptance``): the step z -> z' is kept iff

        V(z') >= V(z) - tol,

    where V is a critic's estimate of pi_z at the actor batch's states (see
    :meth:`~sb3_latent.rela.policies.ResidualLatentPolicy.latent_value`). A non-finite V(z') is rejected.

    :param value_before: V(z), the estimate before the step (finite).
    :param value_after: V(z'), the estimate after it, at the same states and under the same critic.
    :param tol: the largest drop of the estimate accepted (>= 0; 0: no drop at all).
    :return: whether z' is kept.
    """
    return math.isfinite(value_after) and value_after >= value_before - tol


def return_gate_accepts(candidate_return: float, reference_return: float, min_gain: float = 0.0) -> bool:
    """The test of ReLA's ``return_gate`` once a candidate latent z_c has played its training
    episodes: z_c becomes the deployed latent iff

        R(z_c) >= R_ref + g,

    with R(z_c) the mean undiscounted return of those episodes, R_ref the reference of the
    deployed latent (the mean return of the training episodes it played, or the R(z_c) that
    deployed it) and g the gain asked of a candidate (0, or :func:`return_gate_min_gain` with
    ``return_gate_margin``). A non-finite R(z_c) is rejected.

    :param candidate_return: R(z_c).
    :param reference_return: R_ref (finite).
    :param min_gain: g (finite, >= 0).
    :return: whether z_c is deployed.
    """
    return math.isfinite(candidate_return) and candidate_return >= reference_return + min_gain


def return_gate_min_gain(margin: float, pooled_std: float, n_candidate: int, n_reference: int) -> float:
    """The gain a candidate's mean return must show over the reference with ``return_gate_margin``
    (a one-sided two-sample test with a pooled variance):

        g = c * sigma * sqrt(1 / n_c + 1 / n_ref),

    with c the margin (standard errors of the difference of the two means), sigma the pooled
    standard deviation of the training returns around each latent's mean (:func:`pooled_std`),
    n_c the candidate's episodes and n_ref those averaged into the reference.

    :param margin: c (>= 0; 0: g = 0, the plain gate).
    :param pooled_std: sigma (finite, >= 0).
    :param n_candidate: n_c (>= 1).
    :param n_reference: n_ref (>= 1).
    :return: g.
    """
    return margin * pooled_std * math.sqrt(1.0 / n_candidate + 1.0 / n_reference)


def pooled_std(sum_squares: float, dof: int) -> float:
    """The pooled standard deviation sigma = sqrt(SS / dof) of ``return_gate_margin``: SS sums, over
    the latents that played training episodes, the squared deviations of each episode's return from
    its latent's mean, and dof = sum of (episodes - 1). NaN without degrees of freedom.

    :param sum_squares: SS (>= 0).
    :param dof: dof (>= 0).
    :return: sigma.
    """
    return math.sqrt(sum_squares / dof) if dof > 0 else math.nan


def residual_fit(residual: th.Tensor, residual_target: th.Tensor) -> float:
    """The fit of the residual critic on a batch, by which ReLA's ``residual_fit_step`` scales each z step:

        rho = clip(1 - Var[y - Q_1(s, a)] / Var[y - psi(s, a, z_r)^T w_r], 0, 1),

    the share of the variance of the residual's target y - psi(s, a, z_r)^T w_r that Q_res_1(s, a)
    explains (SB3's ``explained_variance``), with y the TD target. 0 where the target has no
    variance or the fit is not finite.

    :param residual: Q_res_1(s, a) of the batch, ``[n, 1]``.
    :param residual_target: y - psi(s, a, z_r)^T w_r of the batch, ``[n, 1]``.
    :return: rho in [0, 1].
    """
    fit = explained_variance(residual.detach().cpu().numpy().ravel(), residual_target.detach().cpu().numpy().ravel())
    return min(max(fit, 0.0), 1.0) if math.isfinite(fit) else 0.0


class ReLA(BFMAdaptationMixin, TD3):
    """Residual Latent Adaptation (paper Section 3.1, Algorithm 1).

    Every env step, ``gradient_steps`` updates (UTD ratio = ``gradient_steps / train_freq``),
    each made of the policy's named equations (:class:`~sb3_latent.rela.policies.ResidualLatentPolicy`):

    - critic: TD on :meth:`~ResidualLatentPolicy.q_values`, Q_k(s, a) = psi(s, a, z_r)^T w_r + Q_res_k(s, a)
      (eq. (3), the psi term frozen), towards :meth:`~ResidualLatentPolicy.td_target`,
      y = r + gamma (psi(s', pi_z(s'), z_r)^T w_r + min_k Q'_res_k(s', pi_z(s') + eps));
    - every ``policy_delay`` updates, the actor step: gradient ascent on z only (eq. (4)) of
      :meth:`~ResidualLatentPolicy.actor_objective`, E_s[psi(s, pi_z(s), z_r)^T w_r + Q_res_1(s, pi_z(s))],
      all BFM weights frozen, then z is projected back onto the sqrt(d) sphere; Polyak update
      of the residual targets. The expectation runs over the batch's next states s': pi_z(s')
      and psi(s', pi_z(s'), z_r) are computed once, for the target and the actor step together.

    The replay buffer (:class:`~sb3_latent.rela.buffers.BaseValueReplayBuffer`) caches what the
    frozen BFM gives of each transition; its samples pass it to those methods as arguments.

    Variants (paper Table 5): ``z_init="random"`` (no-I), ``residual_critic=False`` (no-R, a
    2x1024 TD3 critic from scratch), ``warm_start_steps=5000`` (warm start), ``critic_warmup_steps``,
    ``trust_region_min_cos``, ``z_acceptance``, ``residual_fit_step`` and ``return_gate`` (with its
    ``return_gate_margin``; five remedies for the early drop: see the parameters), ``adapt="actor"`` (ReLA-a: train
    all weights of a copy of the BFM actor instead of z).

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
        which the paper leaves open).
    :param trust_region_min_cos: if set, after every z step z is projected onto the cap of
        the sphere where its cosine similarity to z_r is at least this value (a trust region on
        z, the second remedy tried for the early drop). Why: the frozen base critic
        psi(s, a, z_r)^T w_r is the value of pi_{z_r}, so its action-gradient is a trustworthy
        improvement direction only for policies close to pi_{z_r}. Only with ``adapt="z"`` and
        ``z_init="zero_shot"``.
    :param z_acceptance: if set, an acceptance test of every z step (a third remedy for the
        early drop): after the step z -> z' (and the trust region's projection), the estimate
        V of both latents at the actor batch's next states s' is compared, and z' is kept only if
        V(z') >= V(z) - ``z_acceptance_tol`` (:func:`z_step_accepted`); otherwise z is restored
        (Adam's moments keep the rejected step's gradient) and the rejection counted
        (``train/z_rejected``, :attr:`z_rejections`). ``"full"``: V(z) = E_s'[psi(s', pi_z(s'), z_r)^T w_r
        + Q_res_1(s', pi_z(s'))], the objective the step ascends, so only steps that overshoot it
        are rejected; ``"base"``: V(z) = E_s'[psi(s', pi_z(s'), z_r)^T w_r], the frozen base critic
        alone, so the residual critic, fitted on little data early on, can move z only where the
        pretrained critic does not value pi_z lower. Only with ``adapt="z"``; ``"base"`` needs
        ``residual_critic=True``.
    :param residual_fit_step: if True, every z step is scaled by the residual critic's fit on
        the batch (a fourth remedy for the early drop): z <- z + rho (z_step - z), before the
        projection onto the sphere, with rho in [0, 1] the share of the residual's TD target
        that Q_res_1 explains (:func:`residual_fit`). An untrained residual critic (rho ~ 0)
        leaves z where it is; the steps grow as it learns the errors of the frozen base critic.
        Logged as ``train/z_step_scale``. With ``trust_region_min_cos`` too, the scaled step is
        projected onto the cap. Only with ``adapt="z"`` and ``residual_critic=True``.
    :param return_gate: if True, the latent the model deploys (``predict(..., deterministic=True)``,
        :attr:`z`, what an evaluation runs) changes only on the evidence of the env's returns (a
        fifth remedy for the early drop): training episodes are played by one candidate z_c at a
        time, the trained z as it was when the previous candidate's last episode ended, held for
        ``return_gate_episodes`` episodes (plus the exploration noise; ``predict(...,
        deterministic=False)`` acts with it), and then z_c is deployed iff its mean return over
        them (SB3's ``Monitor``) passes :func:`return_gate_accepts` against the deployed latent's
        reference R_ref. R_ref starts as the mean return of the episodes the initial latent plays
        (at least ``return_gate_episodes`` with finite returns, and every one before z first moves,
        as in the warm start) and becomes R(z_c) when z_c is deployed. The
        training itself (critic, z steps) is plain ReLA's; the returns of the training episodes are
        the candidates', which can drop. Logged as ``adaptation/gate_deployments``,
        ``adaptation/gate_reference`` and ``adaptation/gate_cos_sim_zr`` (of the deployed latent;
        ``adaptation/cos_sim_zr`` is the trained z's). Only with ``adapt="z"`` and one env.
    :param return_gate_episodes: the training episodes each candidate of ``return_gate`` plays
        before its test (>= 1): more episodes, a less noisy test, fewer candidates.
    :param return_gate_margin: the standard errors c by which a candidate's mean return must beat
        R_ref (>= 0; 0: the plain gate): the gate asks a gain of :func:`return_gate_min_gain`, with
        sigma the pooled spread of the training returns played so far (:func:`pooled_std`), so that a
        candidate whose few episodes are lucky draws of a noisy task (e.g. quadruped's initial
        orientation) is deployed less often. Logged as ``adaptation/gate_return_std``. Only with
        ``return_gate`` and ``return_gate_episodes >= 2`` (a spread needs two returns of one latent).
    :param return_gate_paired: if True, each test of ``return_gate`` is a duel from shared reset
        states: the deployed latent plays ``return_gate_episodes`` episodes from fresh reset seeds
        (drawn from NumPy's generator, which ``seed`` seeds), then the candidate (the trained z at
        that moment) plays from the same seeds, and R_ref is the deployed latent's mean return in
        that duel. The spread of returns across initial states (e.g. quadruped's orientation) then
        falls on both sides of the test alike, and R_ref is never a lucky candidate's old score.
        Twice the episodes per candidate. The gate reseeds the env after each training episode
        (``VecEnv.seed`` and a reset: SB3's ``Monitor`` must allow early resets, its default; a
        ``VecNormalize`` counts both resets' observations); a ``learn`` that resets the env (the
        first, ``reset_num_timesteps=True``, or the first after ``load``, whose ``force_reset``
        is True by default) starts a new duel. Only with ``return_gate``, without ``return_gate_margin``.
    :param z_acceptance_tol: the largest drop of V accepted by ``z_acceptance`` (>= 0, in the
        critic's units, a discounted return; 0: none). V carries the rounding of the matmuls
        (bf16 under ``torch.set_float32_matmul_precision("medium")``), which can exceed the
        change one small z step makes: below that rounding, the test rejects steps at random.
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
    :param policy_kwargs: extra arguments of the policy (e.g. ``critic_arch``; not ``adapt``,
        ``residual_critic`` nor ``return_gate``, which are arguments of ReLA itself).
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
        z_acceptance: str | None = None,
        z_acceptance_tol: float = 0.0,
        residual_fit_step: bool = False,
        return_gate: bool = False,
        return_gate_episodes: int = 1,
        return_gate_margin: float = 0.0,
        return_gate_paired: bool = False,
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
            ints={
                "buffer_size": buffer_size,
                "critic_warmup_steps": critic_warmup_steps,
                "batch_size": batch_size,
                "gradient_steps": gradient_steps,
                "policy_delay": policy_delay,
                "return_gate_episodes": return_gate_episodes,
            },
            bools={
                "residual_critic": residual_critic,
                "optimize_memory_usage": optimize_memory_usage,
                "residual_fit_step": residual_fit_step,
                "return_gate": return_gate,
                "return_gate_paired": return_gate_paired,
            },
            numbers={"z_acceptance_tol": z_acceptance_tol, "return_gate_margin": return_gate_margin}
            | ({} if trust_region_min_cos is None else {"trust_region_min_cos": trust_region_min_cos}),
        )
        for key in ("adapt", "residual_critic", "return_gate"):
            if key in (policy_kwargs or {}):
                raise ValueError(
                    f"ReLA: {key} is ReLA's own argument (the checks of the variants need it), not a policy_kwargs key"
                )
        self._check_variants(
            critic_warmup_steps,
            trust_region_min_cos,
            z_acceptance,
            z_acceptance_tol,
            residual_fit_step,
            return_gate,
            return_gate_episodes,
            return_gate_margin,
            return_gate_paired,
            adapt,
            residual_critic,
            z_init,
        )
        env, _, latent = split_env(env)
        self._prepare(env if _init_setup_model else None, bfm, latent, z_init, warm_start_steps)
        if gamma is None and isinstance(self.bfm, BaseBFM):
            gamma = float(self.bfm.config.discount)
        self.critic_warmup_steps = critic_warmup_steps
        self.trust_region_min_cos = trust_region_min_cos
        self.z_acceptance, self.z_acceptance_tol = z_acceptance, float(z_acceptance_tol)
        self.residual_fit_step = residual_fit_step
        self.return_gate, self.return_gate_episodes = return_gate, return_gate_episodes
        self.return_gate_margin, self.return_gate_paired = float(return_gate_margin), return_gate_paired
        #: ``return_gate``: the deployed latent's reference return R_ref (None before its first
        #: finite episode return), the episodes averaged into it, the deployments of a candidate
        #: so far, the returns of the episodes the candidate now playing has played, and the sum
        #: of squares and degrees of freedom of :func:`pooled_std` over the returns played so far.
        self.gate_reference: float | None = None
        self.gate_reference_episodes = 0
        self.gate_deployments = 0
        self.gate_candidate_returns: list[float] = []
        self.gate_return_ss = 0.0
        self.gate_return_dof = 0
        #: ``return_gate_paired``: the reset seeds of the duel now played, and the deployed latent's returns in it.
        self.gate_duel_seeds: list[int] = []
        self.gate_duel_reference_returns: list[float] = []
        #: Actor steps whose z was rejected by ``z_acceptance`` and restored.
        self.z_rejections = 0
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
            policy_kwargs={
                "adapt": adapt,
                "residual_critic": residual_critic,
                "return_gate": return_gate,
                **(policy_kwargs or {}),
            },
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=_init_setup_model,
        )

    @staticmethod
    def _check_variants(
        critic_warmup_steps: int,
        trust_region_min_cos: float | None,
        z_acceptance: str | None,
        tol: float,
        residual_fit_step: bool,
        return_gate: bool,
        return_gate_episodes: int,
        return_gate_margin: float,
        return_gate_paired: bool,
        adapt: str,
        residual_critic: bool,
        z_init: str,
    ) -> None:
        """Raise a ``ValueError`` naming the early-drop remedy whose value, or whose pairing with
        ``adapt``, ``residual_critic`` or ``z_init``, cannot work (the remedies' types are checked
        before; ``adapt`` and ``z_init`` themselves after)."""
        if critic_warmup_steps < 0:
            raise ValueError(f"critic_warmup_steps={critic_warmup_steps}: expected >= 0")
        if trust_region_min_cos is not None and not -1.0 <= trust_region_min_cos <= 1.0:
            raise ValueError(f"trust_region_min_cos={trust_region_min_cos}: expected a cosine in [-1, 1]")
        if not math.isfinite(tol) or tol < 0:
            raise ValueError(f"z_acceptance_tol={tol}: expected a finite tolerance >= 0")
        if z_acceptance is None and tol != 0:
            raise ValueError(f"z_acceptance_tol={tol} is used by the z acceptance test: set z_acceptance too")
        if return_gate_episodes < 1:
            raise ValueError(f"return_gate_episodes={return_gate_episodes}: expected >= 1")
        if not return_gate and return_gate_episodes != 1:
            raise ValueError(f"return_gate_episodes={return_gate_episodes} is used by the return gate: set return_gate too")
        if not math.isfinite(return_gate_margin) or return_gate_margin < 0:
            raise ValueError(f"return_gate_margin={return_gate_margin}: expected a finite margin >= 0")
        if return_gate_margin > 0 and (not return_gate or return_gate_episodes < 2):
            raise ValueError(
                f"return_gate_margin={return_gate_margin} needs the return gate with return_gate_episodes >= 2 (the "
                f"spread of a candidate's returns), got return_gate={return_gate}, return_gate_episodes={return_gate_episodes}"
            )
        if return_gate_paired and not return_gate:
            raise ValueError("return_gate_paired=True makes each test of the return gate a duel: set return_gate too")
        if return_gate_paired and return_gate_margin > 0:
            raise ValueError(
                f"return_gate_margin={return_gate_margin} with return_gate_paired=True: the margin's spread is that of "
                "the returns across reset states, which a duel's shared starts leave out of the test; use one of them"
            )
        if z_acceptance is not None and z_acceptance not in Z_ACCEPTANCE_MODES:
            raise ValueError(f"z_acceptance={z_acceptance!r}: expected one of {Z_ACCEPTANCE_MODES} or None")
        on_z = {
            "trust_region_min_cos": trust_region_min_cos is not None,
            "z_acceptance": z_acceptance is not None,
            "residual_fit_step": residual_fit_step,
            "return_gate": return_gate,
        }
        if adapt != "z" and any(on_z.values()):
            names = ", ".join(name for name, on in on_z.items() if on)
            raise ValueError(f"{names}: only with adapt='z' (a remedy that acts on the latent z), got adapt={adapt!r}")
        if not residual_critic and (z_acceptance == "base" or residual_fit_step):
            name = "z_acceptance='base'" if z_acceptance == "base" else "residual_fit_step"
            raise ValueError(f"{name} needs the frozen base critic and its residual: residual_critic=True")
        if trust_region_min_cos is not None and z_init == "random":
            raise ValueError(
                f"trust_region_min_cos keeps z near z_r: it needs z_init='zero_shot', got z_init={z_init!r} "
                "(a random start lies outside the trust region)"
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
        and the state-only parts of pi_z(s') and psi(s', ., z_r) (:mod:`sb3_latent.rela.state_parts`,
        for a BFM that has them)."""
        buffer = getattr(self, "replay_buffer", None)
        if isinstance(buffer, BaseValueReplayBuffer):
            cached = self._use_replay_cache()
            buffer.set_cache_fns(
                self.policy.base_q if cached and self.policy.residual_critic else None,
                self.policy.next_state_parts if cached and has_state_parts(self.policy.bfm) else None,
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
        policy = self.policy
        policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        actor_losses, critic_losses, z_step_scales = [], [], []
        for _ in range(gradient_steps):
            self._n_updates += 1
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            discounts = data.discounts if data.discounts is not None else self.gamma
            # What the frozen BFM gives of the sampled transitions, cached by BaseValueReplayBuffer
            # (None from another buffer class: then computed by the policy).
            base_values, next_state_parts = getattr(data, "base_values", None), getattr(data, "next_state_parts", None)
            delayed_step = self._n_updates % self.policy_delay == 0
            actor_step = delayed_step and self._n_updates > self.critic_warmup_steps

            # pi_z(s') and its base value serve both the TD target and, on actor steps, the
            # actor objective over the batch's next states s' (visited states, like s).
            with th.set_grad_enabled(actor_step):
                next_actions, next_base = policy.act_with_base_value(data.next_observations, next_state_parts)
            target_q = policy.td_target(
                data.rewards,
                data.dones,
                discounts,
                data.next_observations,
                next_actions,
                next_base,
                self.target_policy_noise,
                self.target_noise_clip,
            )
            if base_values is None and self.residual_fit_step:  # computed once: q_values and the fit both need it
                with th.no_grad():
                    base_values = policy.base_q(data.observations, data.actions)
            current_q = policy.q_values(data.observations, data.actions, base_values)
            critic_loss = sum(F.mse_loss(q, target_q) for q in current_q)
            assert isinstance(critic_loss, th.Tensor)
            critic_stepped = self._optimizer_step("critic", self.critic.optimizer, critic_loss)
            if critic_stepped:
                critic_losses.append(critic_loss.item())

            if actor_step and critic_stepped:  # never move z on a critic that could not learn from this batch
                actor_loss = -policy.actor_objective(data.next_observations, next_actions, next_base)
                keep_z = self.z_acceptance is not None or self.residual_fit_step
                z_before = self.actor.z.detach().clone() if keep_z else None
                if self._optimizer_step("actor", self.actor.optimizer, actor_loss):
                    if self.residual_fit_step:
                        z_step_scales.append(self._scale_z_step(z_before, base_values, current_q[0], target_q))
                    self.actor.after_step()
                    if self.trust_region_min_cos is not None:
                        with th.no_grad():
                            self.actor.z.copy_(project_to_cap(self.actor.z, policy.z_r, self.trust_region_min_cos))
                    if self.z_acceptance is not None:
                        value_before = -actor_loss if self.z_acceptance == "full" else next_base.mean()  # type: ignore[union-attr]
                        self._accept_or_restore_z(z_before, value_before.item(), data.next_observations, next_state_parts)
                    actor_losses.append(actor_loss.item())
            if delayed_step:
                policy.critic_soft_update(self.tau)

        self._record_train(actor_losses, critic_losses, z_step_scales)

    def _record_train(self, actor_losses: list[float], critic_losses: list[float], z_step_scales: list[float]) -> None:
        """The logger keys of :meth:`train` (its losses, the counters of the skips and of the remedies)."""
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if actor_losses:
            self.logger.record("train/actor_loss", np.mean(actor_losses))
        if critic_losses:
            self.logger.record("train/critic_loss", np.mean(critic_losses))
        self.logger.record("train/nonfinite_skipped_critic", self._nonfinite_skips["critic"])
        self.logger.record("train/nonfinite_skipped_actor", self._nonfinite_skips["actor"])
        if self.z_acceptance is not None:
            self.logger.record("train/z_rejected", self.z_rejections)
        if self.return_gate:
            self.logger.record("adaptation/gate_deployments", self.gate_deployments)
            if self.gate_reference is not None:
                self.logger.record("adaptation/gate_reference", self.gate_reference)
            if self.return_gate_margin > 0 and self.gate_return_dof > 0:
                self.logger.record("adaptation/gate_return_std", pooled_std(self.gate_return_ss, self.gate_return_dof))
            deployed = self.policy.z_deployed
            self.logger.record("adaptation/gate_cos_sim_zr", F.cosine_similarity(deployed, self.policy.z_r, dim=0).item())
        if z_step_scales:
            self.logger.record("train/z_step_scale", np.mean(z_step_scales))
        self._record_adaptation()

    def _scale_z_step(self, z_before: th.Tensor, base_values: th.Tensor, q_1: th.Tensor, target_q: th.Tensor) -> float:
        """``residual_fit_step``: shrink the z step just taken to z_before + rho (z - z_before), with
        rho the :func:`residual_fit` of the batch (before the critic step on it).

        :param z_before: z before the step.
        :param base_values: psi(s, a, z_r)^T w_r of the batch.
        :param q_1: Q_1(s, a) = psi(s, a, z_r)^T w_r + Q_res_1(s, a) of the batch.
        :param target_q: the TD target y of the batch.
        :return: rho.
        """
        with th.no_grad():
            rho = residual_fit(q_1 - base_values, target_q - base_values)
            self.actor.z.copy_(z_before + rho * (self.actor.z - z_before))
        return rho

    def _accept_or_restore_z(
        self, z_before: th.Tensor, value_before: float, obs: th.Tensor, state_parts: dict[str, th.Tensor] | None
    ) -> None:
        """The acceptance test of the z step just taken (``z_acceptance``): keep the new z if
        :func:`z_step_accepted` by the estimate at the actor batch's states ``obs``, else put
        ``z_before`` back and count the rejection.

        :param z_before: z before the step.
        :param value_before: V(z_before) at ``obs`` under the current critic.
        """
        value_after = self.policy.latent_value(obs, state_parts, with_residual=self.z_acceptance == "full")
        if not z_step_accepted(value_before, value_after, self.z_acceptance_tol):
            with th.no_grad():
                self.actor.z.copy_(z_before)
            self.z_rejections += 1

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        """SB3's, refusing ``return_gate`` on several envs or on an env without SB3's ``Monitor``
        (whose episode returns the gate reads; SB3 wraps a single env in one)."""
        if self.return_gate and self.n_envs != 1:
            raise ValueError(f"return_gate judges one training episode at a time: it needs one env, got {self.n_envs}")
        if self.return_gate and self.env is not None and not self.env.env_is_wrapped(Monitor)[0]:
            raise ValueError(
                "return_gate reads the training episodes' returns from SB3's Monitor: wrap the env in "
                "stable_baselines3.common.monitor.Monitor (make_vec_env does)"
            )
        fresh_env = reset_num_timesteps or self._last_obs is None
        setup = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if self.return_gate and self.return_gate_paired and fresh_env:
            self._start_duel()
        return setup

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: Any,
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """The mixin's, then with ``return_gate`` an episode's end runs the gate on the Monitor's
        return of the episode (the env's rewards, before any VecNormalize): :meth:`_end_gated_episode`."""
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        if self.return_gate and dones[0] and "episode" in infos[0]:
            episode_return = float(infos[0]["episode"]["r"])
            if self.return_gate_paired:
                self._end_duel_episode(episode_return)
            else:
                self._end_gated_episode(episode_return)

    def _end_gated_episode(self, episode_return: float) -> None:
        """``return_gate`` at the end of a training episode of return ``episode_return``: if the
        deployed latent played it (to float rounding: a z step of no size can still change z's
        last bits), its reference R_ref becomes the mean of its episodes' returns; otherwise the
        return joins the candidate's, and once it has ``return_gate_episodes`` of them the
        candidate is deployed iff :func:`return_gate_accepts` their mean (with
        ``return_gate_margin``, by :func:`return_gate_min_gain`). After a test (or an episode of
        the deployed latent once it has that many finite returns) the next candidate is the
        trained z as it is now. Finite returns feed the pooled spread (Welford's update for the
        deployed latent's, a candidate's at its test if all are finite).
        """
        policy = self.policy
        with th.no_grad():
            if th.allclose(policy.z_behaviour, policy.z_deployed, rtol=0.0, atol=1e-6):
                if math.isfinite(episode_return):
                    self.gate_reference_episodes += 1
                    reference = self.gate_reference or 0.0
                    self.gate_reference = reference + (episode_return - reference) / self.gate_reference_episodes
                    self.gate_return_ss += (episode_return - reference) * (episode_return - self.gate_reference)
                    self.gate_return_dof += int(self.gate_reference_episodes > 1)
                tested = self.gate_reference_episodes >= self.return_gate_episodes
            else:
                self.gate_candidate_returns.append(episode_return)
                tested = len(self.gate_candidate_returns) == self.return_gate_episodes
                if tested:
                    returns = np.asarray(self.gate_candidate_returns)
                    candidate_return = float(returns.mean())
                    self.gate_candidate_returns = []
                    if np.isfinite(returns).all():
                        self.gate_return_ss += float(((returns - candidate_return) ** 2).sum())
                        self.gate_return_dof += len(returns) - 1
                    if self.gate_reference is not None and self._gate_accepts(candidate_return):
                        policy.z_deployed.copy_(policy.z_behaviour)
                        self.gate_reference, self.gate_reference_episodes = candidate_return, self.return_gate_episodes
                        self.gate_deployments += 1
            if tested:
                policy.z_behaviour.copy_(self.actor.z)

    def _start_duel(self) -> None:
        """``return_gate_paired``: a new duel, with fresh reset seeds; the deployed latent plays
        first, from the first seed."""
        self.gate_duel_seeds = [int(seed) for seed in np.random.randint(0, 2**31 - 1, size=self.return_gate_episodes)]
        self.gate_duel_reference_returns, self.gate_candidate_returns = [], []
        with th.no_grad():
            self.policy.z_behaviour.copy_(self.policy.z_deployed)
        self._reset_env(self.gate_duel_seeds[0])

    def _reset_env(self, seed: int) -> None:
        """Reset the (single) env from reset seed ``seed``, as the next episode's start."""
        assert self.env is not None
        self.env.seed(seed)
        self._last_obs = self.env.reset()  # type: ignore[assignment]
        if self._vec_normalize_env is not None:
            self._last_original_obs = self._vec_normalize_env.get_original_obs()

    def _end_duel_episode(self, episode_return: float) -> None:
        """``return_gate_paired`` at the end of a training episode of return ``episode_return``:
        the deployed latent's returns fill the duel's reference R_ref, then the candidate's; after
        the candidate's last episode it is deployed iff :func:`return_gate_accepts` its mean against
        R_ref, and a new duel starts. A new duel starts without a test too where the reference has
        a non-finite return, or where the trained z is still the deployed latent once the reference
        is played (no candidate: during a warm start). Otherwise the next episode starts from the
        duel's next seed.
        """
        k = self.return_gate_episodes
        if len(self.gate_duel_reference_returns) < k:
            self.gate_duel_reference_returns.append(episode_return)
            if len(self.gate_duel_reference_returns) < k:
                self._reset_env(self.gate_duel_seeds[len(self.gate_duel_reference_returns)])
                return
            no_candidate = th.allclose(self.actor.z.detach(), self.policy.z_deployed, rtol=0.0, atol=1e-6)
            if no_candidate or not np.isfinite(self.gate_duel_reference_returns).all():
                self._start_duel()
                return
            with th.no_grad():
                self.policy.z_behaviour.copy_(self.actor.z)
            self._reset_env(self.gate_duel_seeds[0])
            return
        self.gate_candidate_returns.append(episode_return)
        if len(self.gate_candidate_returns) < k:
            self._reset_env(self.gate_duel_seeds[len(self.gate_candidate_returns)])
            return
        self.gate_reference, self.gate_reference_episodes = float(np.mean(self.gate_duel_reference_returns)), k
        if return_gate_accepts(float(np.mean(self.gate_candidate_returns)), self.gate_reference):
            with th.no_grad():
                self.policy.z_deployed.copy_(self.policy.z_behaviour)
            self.gate_deployments += 1
        self._start_duel()

    def _gate_accepts(self, candidate_return: float) -> bool:
        """:func:`return_gate_accepts` of a candidate's mean return against R_ref, asking with
        ``return_gate_margin`` the gain :func:`return_gate_min_gain` (a NaN spread rejects)."""
        min_gain = 0.0
        if self.return_gate_margin > 0:
            sigma = pooled_std(self.gate_return_ss, self.gate_return_dof)
            min_gain = return_gate_min_gain(
                self.return_gate_margin, sigma, self.return_gate_episodes, self.gate_reference_episodes
            )
        return return_gate_accepts(candidate_return, self.gate_reference, min_gain)

    @property
    def z(self) -> np.ndarray:
        """The latent the model deploys: the trained z, or with ``return_gate`` the deployed latent."""
        latent = self.policy.z_deployed if self.return_gate else self.actor.z
        return latent.detach().cpu().numpy().copy()

    @property
    def w_r(self) -> np.ndarray:
        """The task's reward weights (regression scale), used by the frozen base critic."""
        return self.policy.w_r.cpu().numpy().copy()
