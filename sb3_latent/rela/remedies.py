"""Remedies for ReLA's early drop that the paper does not have, one small object each.

:class:`~sb3_latent.rela.ReLA` builds them from its constructor arguments (:func:`build_remedies`,
which :func:`check_remedy_arguments` guards) and calls them at named points of its update
(``train``) and of its rollouts; a remedy left off is ``None`` and changes nothing.

- :class:`CriticWarmup` (``critic_warmup_steps``): the first updates train the critic alone;
- :class:`TrustRegion` (``trust_region_min_cos``): z stays on a cap of the sphere around z_r;
- :class:`ResidualFitStep` (``residual_fit_step``): each z step is scaled by the residual critic's fit;
- :class:`ZAcceptance` (``z_acceptance``, ``z_acceptance_tol``): a z step is undone if the critic's estimate drops;
- :class:`ReturnGate` (``return_gate``, ``return_gate_episodes``, ``return_gate_margin``) and
  :class:`PairedReturnGate` (``return_gate_paired``): the deployed latent changes only on the env's returns.

A remedy holds plain data only (:class:`~sb3_latent.serialization.PlainState`): the zip holds it
without pickle, and a loaded model's remedies resume its state. The tensors a remedy acts on
(z, the policy's latents) are passed to its methods. Why each was tried and what it gave:
``benchmarks/results/rela_remedies.md``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.utils import explained_variance
from stable_baselines3.common.vec_env import VecEnv
from torch.nn import functional as F

from sb3_latent.arguments import check_argument_types
from sb3_latent.bfm.nn import project_to_cap
from sb3_latent.rela.policies import ResidualLatentPolicy
from sb3_latent.serialization import PlainState

#: What judges a z step with ``z_acceptance``: the full critic or its frozen base term.
Z_ACCEPTANCE_MODES = ("full", "base")
#: ReLA's constructor arguments of the remedies, in :func:`check_remedy_arguments`'s order; ReLA keeps them as attributes.
REMEDY_ARGUMENTS = (
    "critic_warmup_steps",
    "trust_region_min_cos",
    "z_acceptance",
    "z_acceptance_tol",
    "residual_fit_step",
    "return_gate",
    "return_gate_episodes",
    "return_gate_margin",
    "return_gate_paired",
)
#: ReLA's keys in ``policy_kwargs`` that would bypass :func:`check_remedy_arguments`.
RELA_ARGUMENTS = ("adapt", "residual_critic", "return_gate")


def z_step_accepted(value_before: float, value_after: float, tol: float) -> bool:
    """The acceptance test of a z step: z -> z' is kept iff V(z') >= V(z) - tol, with V a critic's
    estimate of pi_z at the actor batch's states (:meth:`ZAcceptance.value`). A non-finite V(z') is rejected.

    :param value_before: V(z), the estimate before the step (finite).
    :param value_after: V(z'), the estimate after it, at the same states and under the same critic.
    :param tol: the largest drop of the estimate accepted (>= 0; 0: no drop at all).
    :return: whether z' is kept.
    """
    return math.isfinite(value_after) and value_after >= value_before - tol


def return_gate_accepts(candidate_return: float, reference_return: float, min_gain: float = 0.0) -> bool:
    """The test of the return gate once a candidate latent z_c has played its training episodes:
    z_c is deployed iff R(z_c) >= R_ref + g, with R(z_c) the mean undiscounted return of those
    episodes, R_ref the deployed latent's reference and g the gain asked of a candidate (0, or
    :func:`return_gate_min_gain` with a margin). A non-finite R(z_c) is rejected.

    :param candidate_return: R(z_c).
    :param reference_return: R_ref (finite).
    :param min_gain: g (finite, >= 0).
    :return: whether z_c is deployed.
    """
    return math.isfinite(candidate_return) and candidate_return >= reference_return + min_gain


def return_gate_min_gain(margin: float, pooled_std: float, n_candidate: int, n_reference: int) -> float:
    """The gain a candidate's mean return must show over the reference with a margin (a one-sided
    two-sample test with a pooled variance): g = c * sigma * sqrt(1 / n_c + 1 / n_ref), with c the
    margin (standard errors of the difference of the two means), sigma the pooled standard deviation
    of the training returns around each latent's mean (:func:`pooled_std`), n_c the candidate's
    episodes and n_ref those averaged into the reference.

    :param margin: c (>= 0; 0: g = 0, the plain gate).
    :param pooled_std: sigma (finite, >= 0).
    :param n_candidate: n_c (>= 1).
    :param n_reference: n_ref (>= 1).
    :return: g.
    """
    return margin * pooled_std * math.sqrt(1.0 / n_candidate + 1.0 / n_reference)


def pooled_std(sum_squares: float, dof: int) -> float:
    """The pooled standard deviation sigma = sqrt(SS / dof) of the gate's margin: SS sums, over the
    latents that played training episodes, the squared deviations of each episode's return from its
    latent's mean, and dof = sum of (episodes - 1). NaN without degrees of freedom.

    :param sum_squares: SS (>= 0).
    :param dof: dof (>= 0).
    :return: sigma.
    """
    return math.sqrt(sum_squares / dof) if dof > 0 else math.nan


def residual_fit(residual: th.Tensor, residual_target: th.Tensor) -> float:
    """The fit of the residual critic on a batch, by which :class:`ResidualFitStep` scales a z step:
    rho = clip(1 - Var[y - Q_1(s, a)] / Var[y - psi(s, a, z_r)^T w_r], 0, 1), the share of the variance
    of the residual's target y - psi(s, a, z_r)^T w_r that Q_res_1(s, a) explains (SB3's
    ``explained_variance``), with y the TD target. 0 where the target has no variance or the fit is not finite.

    :param residual: Q_res_1(s, a) of the batch, ``[n, 1]``.
    :param residual_target: y - psi(s, a, z_r)^T w_r of the batch, ``[n, 1]``.
    :return: rho in [0, 1].
    """
    fit = explained_variance(residual.detach().cpu().numpy().ravel(), residual_target.detach().cpu().numpy().ravel())
    return min(max(fit, 0.0), 1.0) if math.isfinite(fit) else 0.0


class Remedy(PlainState):
    """A remedy: its arguments and, for those that count or remember, its state (:attr:`state_names`)."""

    #: The attributes that change as the remedy runs: what a loaded model's remedy resumes.
    state_names: ClassVar[tuple[str, ...]] = ()

    def resumed(self, saved: Any) -> Remedy:
        """This remedy, with the state of ``saved``: the remedy a loaded zip holds, where it is one of this class, or the
        state by name that a zip saved before the remedies were objects holds (:data:`FLAT_STATE`)."""
        state = vars(saved) if type(saved) is type(self) else saved if isinstance(saved, dict) else {}
        vars(self).update({name: state[name] for name in self.state_names if name in state})
        return self


class CriticWarmup(Remedy):
    """``critic_warmup_steps``: after the warm start, the first updates train the critic alone while the actor (z)
    stays at its initial value, so that the residual critic learns the initial policy's errors before the first step.

    :param steps: the updates without an actor step (>= 1).
    """

    def __init__(self, steps: int) -> None:
        self.steps = steps

    def allows_actor_step(self, n_updates: int) -> bool:
        """Whether the update numbered ``n_updates`` (1 for the first) may step the actor."""
        return n_updates > self.steps


class TrustRegion(Remedy):
    """``trust_region_min_cos``: after every z step, z is projected onto the cap of the sqrt(d) sphere where its cosine
    similarity to z_r is at least ``min_cos``. The frozen base critic psi(s, a, z_r)^T w_r is the value of pi_{z_r}:
    its action-gradient is a trustworthy direction only for policies close to pi_{z_r}.

    :param min_cos: the smallest cosine to z_r, in [-1, 1].
    """

    def __init__(self, min_cos: float) -> None:
        self.min_cos = min_cos

    def project(self, z: th.Tensor, z_r: th.Tensor) -> None:
        """Project ``z`` (in place) onto the cap around ``z_r``."""
        with th.no_grad():
            z.copy_(project_to_cap(z, z_r, self.min_cos))


class ResidualFitStep(Remedy):
    """``residual_fit_step``: every z step is scaled by the residual critic's fit on the batch, z <- z_before +
    rho (z - z_before), before the projection onto the sphere (and the trust region's), with rho the
    :func:`residual_fit` of the batch before the critic's step on it. An untrained residual critic (rho ~ 0) leaves
    z where it is; the steps grow as it learns the errors of the frozen base critic. Logged as ``train/z_step_scale``.
    """

    def scale(self, z: th.Tensor, z_before: th.Tensor, base_values: th.Tensor, q_1: th.Tensor, target_q: th.Tensor) -> float:
        """Shrink the z step just taken (``z`` in place).

        :param z: the latent after the step.
        :param z_before: z before the step.
        :param base_values: psi(s, a, z_r)^T w_r of the batch.
        :param q_1: Q_1(s, a) = psi(s, a, z_r)^T w_r + Q_res_1(s, a) of the batch.
        :param target_q: the TD target y of the batch.
        :return: rho.
        """
        with th.no_grad():
            rho = residual_fit(q_1 - base_values, target_q - base_values)
            z.copy_(z_before + rho * (z - z_before))
        return rho


class ZAcceptance(Remedy):
    """``z_acceptance``: after a z step z -> z' (and the trust region's projection), z' is kept only if
    :func:`z_step_accepted` by the estimate V of both latents at the actor batch's next states s'; otherwise z is
    restored (Adam's moments keep the rejected step's gradient) and the rejection counted (``train/z_rejected``).
    ``"full"``: V(z) = E_s'[psi(s', pi_z(s'), z_r)^T w_r + Q_res_1(s', pi_z(s'))], the objective the step ascends, so
    only steps that overshoot it are rejected; ``"base"``: V(z) = E_s'[psi(s', pi_z(s'), z_r)^T w_r], the frozen base
    critic alone, so the residual critic, fitted on little data early on, moves z only where the pretrained critic
    does not value pi_z lower.

    :param mode: ``"full"`` or ``"base"``.
    :param tol: the largest drop of V accepted (>= 0, a discounted return). V carries the rounding of the matmuls
        (bf16 under ``torch.set_float32_matmul_precision("medium")``): below it, the test rejects steps at random.
    """

    state_names = ("rejections",)

    def __init__(self, mode: str, tol: float) -> None:
        self.mode, self.tol = mode, float(tol)
        #: The z steps rejected and undone so far.
        self.rejections = 0

    @th.no_grad()
    def value(self, policy: ResidualLatentPolicy, obs: th.Tensor, state_parts: dict[str, th.Tensor] | None) -> float:
        """V of the policy's current latent at the states ``obs`` (with their stored
        :meth:`~ResidualLatentPolicy.next_state_parts`, if at hand)."""
        actions, base = policy.act_with_base_value(obs, state_parts)
        if self.mode == "base":
            assert base is not None, "the base term needs residual_critic=True"
            return base.mean().item()
        return policy.actor_objective(obs, actions, base).item()

    def judge(
        self,
        policy: ResidualLatentPolicy,
        z_before: th.Tensor,
        objective: th.Tensor,
        next_base: th.Tensor | None,
        obs: th.Tensor,
        state_parts: dict[str, th.Tensor] | None,
    ) -> None:
        """Keep the z step just taken, or put ``z_before`` back and count the rejection.

        :param z_before: z before the step.
        :param objective: the actor objective of the step, V(z_before) with ``"full"``.
        :param next_base: psi(s', pi_z(s'), z_r)^T w_r at z_before, whose mean is V(z_before) with ``"base"``.
        :param obs: the actor batch's states s'.
        :param state_parts: their stored next-state parts, or None.
        """
        value_before = objective if self.mode == "full" else next_base.mean()  # type: ignore[union-attr]
        if not z_step_accepted(value_before.item(), self.value(policy, obs, state_parts), self.tol):
            with th.no_grad():
                policy.actor.z.copy_(z_before)  # type: ignore[union-attr]
            self.rejections += 1


class BaseReturnGate(Remedy):
    """``return_gate``: the latent the model deploys (the policy's ``z_deployed``: ``predict(..., deterministic=True)``,
    ``model.z``) changes only on the evidence of the env's returns (SB3's ``Monitor``). Training episodes are played
    by one candidate z_c at a time (the policy's ``z_behaviour``, plus the exploration noise), and z_c is deployed iff
    :func:`return_gate_accepts` its mean return against the deployed latent's reference R_ref. The training itself is
    plain ReLA's; the training episodes' returns are the candidates', which can drop. Only with one env.

    :param episodes: the episodes of each candidate before its test (>= 1).
    """

    state_names = ("reference", "reference_episodes", "deployments", "candidate_returns")

    def __init__(self, episodes: int) -> None:
        self.episodes = episodes
        #: R_ref (None before the deployed latent's first finite return) and the episodes averaged into it.
        self.reference: float | None = None
        self.reference_episodes = 0
        #: The candidates deployed so far, and the returns of the candidate now playing.
        self.deployments = 0
        self.candidate_returns: list[float] = []

    def check_env(self, env: VecEnv | None, n_envs: int) -> None:
        """Refuse several envs, or an env without SB3's ``Monitor`` (whose returns the gate reads)."""
        if n_envs != 1:
            raise ValueError(f"return_gate judges one training episode at a time: it needs one env, got {n_envs}")
        if env is not None and not env.env_is_wrapped(Monitor)[0]:
            raise ValueError(
                "return_gate reads the training episodes' returns from SB3's Monitor: wrap the env in "
                "stable_baselines3.common.monitor.Monitor (make_vec_env does)"
            )

    def start(self, policy: ResidualLatentPolicy, reset_env: Callable[[int], None]) -> None:
        """At a ``learn`` that resets the env: nothing to do for this gate."""

    def end_episode(self, episode_return: float, policy: ResidualLatentPolicy, reset_env: Callable[[int], None]) -> None:
        """At the end of a training episode of return ``episode_return``."""
        raise NotImplementedError

    def record(self, logger: Logger, policy: ResidualLatentPolicy) -> None:
        """``adaptation/gate_deployments``, ``adaptation/gate_reference`` and ``adaptation/gate_cos_sim_zr`` (of the
        deployed latent; ``adaptation/cos_sim_zr`` is the trained z's)."""
        logger.record("adaptation/gate_deployments", self.deployments)
        if self.reference is not None:
            logger.record("adaptation/gate_reference", self.reference)
        logger.record("adaptation/gate_cos_sim_zr", F.cosine_similarity(policy.z_deployed, policy.z_r, dim=0).item())


class ReturnGate(BaseReturnGate):
    """The return gate: each candidate is the trained z as it was when the previous candidate's last episode ended,
    held for ``episodes`` episodes. R_ref starts as the mean return of the episodes the initial latent plays (at least
    ``episodes`` finite ones, and every one before z first moves, as in the warm start) and becomes R(z_c) when z_c
    is deployed. With a margin c > 0 a candidate needs the gain :func:`return_gate_min_gain`, with sigma the pooled
    spread of the training returns so far (``adaptation/gate_return_std``), so that a candidate whose few episodes
    are lucky draws of a noisy task is deployed less often.

    :param episodes: the episodes of each candidate before its test (>= 1; >= 2 with a margin).
    :param margin: c, in standard errors of the difference of the means (>= 0; 0: no gain asked).
    """

    state_names = (*BaseReturnGate.state_names, "return_ss", "return_dof")

    def __init__(self, episodes: int, margin: float) -> None:
        super().__init__(episodes)
        self.margin = float(margin)
        #: The sum of squares and degrees of freedom of :func:`pooled_std` over the returns played so far.
        self.return_ss = 0.0
        self.return_dof = 0

    def end_episode(self, episode_return: float, policy: ResidualLatentPolicy, reset_env: Callable[[int], None]) -> None:
        """If the deployed latent played the episode (to float rounding: a z step of no size can still change z's last
        bits), its reference becomes the mean of its episodes' returns; otherwise the return joins the candidate's,
        and once it has ``episodes`` of them the candidate is tested. After a test (or an episode of the deployed
        latent once it has that many finite returns) the next candidate is the trained z as it is now. Finite returns
        feed the pooled spread (Welford's update for the deployed latent's, a candidate's at its test if all are finite).
        """
        with th.no_grad():
            if th.allclose(policy.z_behaviour, policy.z_deployed, rtol=0.0, atol=1e-6):
                if math.isfinite(episode_return):
                    self.reference_episodes += 1
                    reference = self.reference or 0.0
                    self.reference = reference + (episode_return - reference) / self.reference_episodes
                    self.return_ss += (episode_return - reference) * (episode_return - self.reference)
                    self.return_dof += int(self.reference_episodes > 1)
                tested = self.reference_episodes >= self.episodes
            else:
                self.candidate_returns.append(episode_return)
                tested = len(self.candidate_returns) == self.episodes
                if tested:
                    returns = np.asarray(self.candidate_returns)
                    candidate_return = float(returns.mean())
                    self.candidate_returns = []
                    if np.isfinite(returns).all():
                        self.return_ss += float(((returns - candidate_return) ** 2).sum())
                        self.return_dof += len(returns) - 1
                    if self.reference is not None and self.accepts(candidate_return):
                        policy.z_deployed.copy_(policy.z_behaviour)
                        self.reference, self.reference_episodes = candidate_return, self.episodes
                        self.deployments += 1
            if tested:
                policy.z_behaviour.copy_(policy.actor.z)

    def accepts(self, candidate_return: float) -> bool:
        """:func:`return_gate_accepts` of a candidate's mean return against R_ref, with the margin's gain (a NaN
        spread rejects)."""
        min_gain = 0.0
        if self.margin > 0:
            sigma = pooled_std(self.return_ss, self.return_dof)
            min_gain = return_gate_min_gain(self.margin, sigma, self.episodes, self.reference_episodes)
        return return_gate_accepts(candidate_return, self.reference, min_gain)  # type: ignore[arg-type]

    def record(self, logger: Logger, policy: ResidualLatentPolicy) -> None:
        """The gate's keys, and ``adaptation/gate_return_std`` with a margin."""
        super().record(logger, policy)
        if self.margin > 0 and self.return_dof > 0:
            logger.record("adaptation/gate_return_std", pooled_std(self.return_ss, self.return_dof))


class PairedReturnGate(BaseReturnGate):
    """``return_gate_paired``: each test of the gate is a duel from shared reset states. The deployed latent plays
    ``episodes`` episodes from fresh reset seeds (drawn from NumPy's generator, which ``seed`` seeds), then the
    candidate (the trained z at that moment) plays from the same seeds, and R_ref is the deployed latent's mean return
    in that duel: the spread of returns across initial states falls on both sides of the test alike. Twice the episodes
    per candidate. The env is reseeded after each training episode (``VecEnv.seed`` and a reset: SB3's ``Monitor``
    must allow early resets, its default; a ``VecNormalize`` counts both resets' observations); a ``learn`` that resets
    the env (the first, or the first after ``load`` with ``force_reset=True``) starts a new duel.

    :param episodes: the episodes of each side of a duel (>= 1).
    """

    state_names = (*BaseReturnGate.state_names, "duel_seeds", "duel_reference_returns")

    def __init__(self, episodes: int) -> None:
        super().__init__(episodes)
        #: The reset seeds of the duel now played, and the deployed latent's returns in it.
        self.duel_seeds: list[int] = []
        self.duel_reference_returns: list[float] = []

    def start(self, policy: ResidualLatentPolicy, reset_env: Callable[[int], None]) -> None:
        """A new duel, with fresh reset seeds; the deployed latent plays first, from the first seed."""
        self.duel_seeds = [int(seed) for seed in np.random.randint(0, 2**31 - 1, size=self.episodes)]
        self.duel_reference_returns, self.candidate_returns = [], []
        with th.no_grad():
            policy.z_behaviour.copy_(policy.z_deployed)
        reset_env(self.duel_seeds[0])

    def end_episode(self, episode_return: float, policy: ResidualLatentPolicy, reset_env: Callable[[int], None]) -> None:
        """The deployed latent's returns fill the duel's reference, then the candidate's; after the candidate's last
        episode it is deployed iff :func:`return_gate_accepts` its mean against R_ref, and a new duel starts. A new duel
        starts without a test too where the reference has a non-finite return, or where the trained z is still the
        deployed latent once the reference is played (no candidate: during a warm start). Otherwise the next episode
        starts from the duel's next seed.
        """
        k = self.episodes
        if len(self.duel_reference_returns) < k:
            self.duel_reference_returns.append(episode_return)
            if len(self.duel_reference_returns) < k:
                reset_env(self.duel_seeds[len(self.duel_reference_returns)])
                return
            no_candidate = th.allclose(policy.actor.z.detach(), policy.z_deployed, rtol=0.0, atol=1e-6)  # type: ignore[union-attr]
            if no_candidate or not np.isfinite(self.duel_reference_returns).all():
                self.start(policy, reset_env)
                return
            with th.no_grad():
                policy.z_behaviour.copy_(policy.actor.z)  # type: ignore[union-attr]
            reset_env(self.duel_seeds[0])
            return
        self.candidate_returns.append(episode_return)
        if len(self.candidate_returns) < k:
            reset_env(self.duel_seeds[len(self.candidate_returns)])
            return
        self.reference, self.reference_episodes = float(np.mean(self.duel_reference_returns)), k
        if return_gate_accepts(float(np.mean(self.candidate_returns)), self.reference):
            with th.no_grad():
                policy.z_deployed.copy_(policy.z_behaviour)
            self.deployments += 1
        self.start(policy, reset_env)


def check_remedy_arguments(
    owner: str, arguments: dict[str, Any], adapt: str, residual_critic: bool, z_init: str, policy_kwargs: dict[str, Any] | None
) -> None:
    """Raise a ``TypeError`` or ``ValueError`` naming the remedy argument whose type, value, or pairing with ``adapt``,
    ``residual_critic`` or ``z_init`` cannot work (``adapt`` and ``z_init`` themselves are checked after).

    :param owner: the algorithm (named in the type errors), e.g. ``"ReLA"``.
    :param arguments: ReLA's attributes, which hold its :data:`REMEDY_ARGUMENTS`.
    :param policy_kwargs: ReLA's ``policy_kwargs``, which must not hold :data:`RELA_ARGUMENTS` (they would bypass this).
    """
    warmup, min_cos, mode, tol, fit_step, gate, episodes, margin, paired = (arguments[name] for name in REMEDY_ARGUMENTS)
    check_argument_types(
        owner,
        ints={"critic_warmup_steps": warmup, "return_gate_episodes": episodes},
        bools={"residual_fit_step": fit_step, "return_gate": gate, "return_gate_paired": paired},
        numbers={"z_acceptance_tol": tol, "return_gate_margin": margin}
        | ({} if min_cos is None else {"trust_region_min_cos": min_cos}),
    )
    for key in RELA_ARGUMENTS:
        if key in (policy_kwargs or {}):
            raise ValueError(
                f"ReLA: {key} is ReLA's own argument (the checks of the variants need it), not a policy_kwargs key"
            )
    if warmup < 0:
        raise ValueError(f"critic_warmup_steps={warmup}: expected >= 0")
    if min_cos is not None and not -1.0 <= min_cos <= 1.0:
        raise ValueError(f"trust_region_min_cos={min_cos}: expected a cosine in [-1, 1]")
    if not math.isfinite(tol) or tol < 0:
        raise ValueError(f"z_acceptance_tol={tol}: expected a finite tolerance >= 0")
    if mode is None and tol != 0:
        raise ValueError(f"z_acceptance_tol={tol} is used by the z acceptance test: set z_acceptance too")
    _check_gate_arguments(gate, episodes, margin, paired)
    if mode is not None and mode not in Z_ACCEPTANCE_MODES:
        raise ValueError(f"z_acceptance={mode!r}: expected one of {Z_ACCEPTANCE_MODES} or None")
    on_z = {
        "trust_region_min_cos": min_cos is not None,
        "z_acceptance": mode is not None,
        "residual_fit_step": fit_step,
        "return_gate": gate,
    }
    if adapt != "z" and any(on_z.values()):
        names = ", ".join(name for name, on in on_z.items() if on)
        raise ValueError(f"{names}: only with adapt='z' (a remedy that acts on the latent z), got adapt={adapt!r}")
    if not residual_critic and (mode == "base" or fit_step):
        name = "z_acceptance='base'" if mode == "base" else "residual_fit_step"
        raise ValueError(f"{name} needs the frozen base critic and its residual: residual_critic=True")
    if min_cos is not None and z_init == "random":
        raise ValueError(
            f"trust_region_min_cos keeps z near z_r: it needs z_init='zero_shot', got z_init={z_init!r} "
            "(a random start lies outside the trust region)"
        )


def _check_gate_arguments(gate: bool, episodes: int, margin: float, paired: bool) -> None:
    """The return gate's part of :func:`check_remedy_arguments`."""
    if episodes < 1:
        raise ValueError(f"return_gate_episodes={episodes}: expected >= 1")
    if not gate and episodes != 1:
        raise ValueError(f"return_gate_episodes={episodes} is used by the return gate: set return_gate too")
    if not math.isfinite(margin) or margin < 0:
        raise ValueError(f"return_gate_margin={margin}: expected a finite margin >= 0")
    if margin > 0 and (not gate or episodes < 2):
        raise ValueError(
            f"return_gate_margin={margin} needs the return gate with return_gate_episodes >= 2 (the "
            f"spread of a candidate's returns), got return_gate={gate}, return_gate_episodes={episodes}"
        )
    if paired and not gate:
        raise ValueError("return_gate_paired=True makes each test of the return gate a duel: set return_gate too")
    if paired and margin > 0:
        raise ValueError(
            f"return_gate_margin={margin} with return_gate_paired=True: the margin's spread is that of "
            "the returns across reset states, which a duel's shared starts leave out of the test; use one of them"
        )


#: The remedies' state as zips saved before the remedies were objects hold it: ReLA's attribute -> the remedy's.
FLAT_STATE = {
    "z_rejections": "rejections",
    **{f"gate_{name}": name for name in dict.fromkeys((*ReturnGate.state_names, *PairedReturnGate.state_names))},
}


def build_remedies(attributes: dict[str, Any]) -> dict[str, Remedy | None]:
    """ReLA's remedies by the name of the attribute that holds each, ``None`` where off: each built from ReLA's
    :data:`REMEDY_ARGUMENTS` (checked by :func:`check_remedy_arguments`) and resuming the state of the remedy that
    ``attributes`` holds under its name (a loaded model's, from its zip), or of its :data:`FLAT_STATE`.

    :param attributes: ReLA's attributes (the flat state of an earlier version's zip is popped from them).
    """
    warmup, min_cos, mode, tol, fit_step, gate, episodes, margin, paired = (attributes[name] for name in REMEDY_ARGUMENTS)
    flat = {FLAT_STATE[key]: attributes.pop(key) for key in list(attributes) if key in FLAT_STATE}
    remedies: dict[str, Remedy | None] = {
        "critic_warmup": CriticWarmup(warmup) if warmup > 0 else None,
        "trust_region": None if min_cos is None else TrustRegion(min_cos),
        "fit_step": ResidualFitStep() if fit_step else None,
        "acceptance": None if mode is None else ZAcceptance(mode, tol),
        "gate": (PairedReturnGate(episodes) if paired else ReturnGate(episodes, margin)) if gate else None,
    }
    return {name: None if remedy is None else remedy.resumed(attributes.get(name, flat)) for name, remedy in remedies.items()}
