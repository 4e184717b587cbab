"""ReLA: Residual Latent Adaptation (paper Section 3.1, Algorithm 1), a subclass of SB3's TD3.

Every env step, ``gradient_steps`` updates (UTD ratio = ``gradient_steps / train_freq``), each made
of the policy's named equations (:class:`~sb3_latent.rela.policies.ResidualLatentPolicy`):

- critic: TD on :meth:`~ResidualLatentPolicy.q_values`, Q_k(s, a) = psi(s, a, z_r)^T w_r + Q_res_k(s, a)
  (eq. (3), the psi term frozen), towards :meth:`~ResidualLatentPolicy.td_target`,
  y = r + gamma (psi(s', pi_z(s'), z_r)^T w_r + min_k Q'_res_k(s', pi_z(s') + eps));
- every ``policy_delay`` updates, the actor step: gradient ascent on z only (eq. (4)) of
  :meth:`~ResidualLatentPolicy.actor_objective`, E_s[psi(s, pi_z(s), z_r)^T w_r + Q_res_1(s, pi_z(s))],
  all BFM weights frozen, then z is projected back onto the sqrt(d) sphere; Polyak update of the
  residual targets. The expectation runs over the batch's next states s': pi_z(s') and
  psi(s', pi_z(s'), z_r) are computed once, for the target and the actor step together.

Paper Table 5's variants: ``z_init="random"`` (no-I), ``residual_critic=False`` (no-R, a 2x1024 TD3
critic from scratch), ``warm_start_steps=5000`` (warm start), ``adapt="actor"`` (ReLA-a).

The replay buffer (:class:`~sb3_latent.rela.buffers.BaseValueReplayBuffer`) caches what the frozen
BFM gives of each transition; its samples pass it to those methods as arguments. A NaN/inf in a
loss or a gradient is counted (``train/nonfinite_skipped_critic``, ``train/nonfinite_skipped_actor``)
and that optimiser step skipped: z keeps its last good value, and no actor step follows a skipped
critic step. The remedies for the early drop that the paper leaves open (:mod:`sb3_latent.rela.remedies`)
are called at named points of :meth:`ReLA.train` and of the rollouts.

ReLA acts on the **task env**, with env actions: the replay buffer stores the executed env
actions, exploration noise is SB3's ``action_noise`` in action space (Algorithm 1:
a_t = pi_z(s_t) + eps). ``env`` is a task env or id (``sb3_latent/<domain>-<task>-v0``) or a
VecEnv of task envs, or a :class:`~sb3_latent.latent_env.BFMLatentEnv` (or a latent id
``...-latent-v0``), whose task env, BFM and z_r / w_r ReLA takes (``bfm`` must then be ``None``
or that same model; the latent env's own ``action_noise`` is not used).

Saving: the zip holds the latent z (or the actor copy), the critics, z_r, w_r, the remedies with
their state, the path (or shipped name) of the BFM checkpoint and a SHA-256 fingerprint of its
weights -- not the BFM's weights. ``ReLA.load(path)`` reloads the BFM from the recorded checkpoint;
pass ``bfm=`` (or a latent env as ``env``) for a model built in memory or moved elsewhere. A BFM
whose weights do not match the fingerprint is refused.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3 import TD3
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from torch.nn import functional as F

from sb3_latent.arguments import check_argument_types
from sb3_latent.bfm.base import BaseBFM
from sb3_latent.common.adaptation import BFMAdaptationMixin, BFMArg, split_env
from sb3_latent.rela.buffers import BaseValueReplayBuffer
from sb3_latent.rela.policies import ResidualLatentPolicy
from sb3_latent.rela.remedies import (
    BaseReturnGate,
    CriticWarmup,
    ResidualFitStep,
    TrustRegion,
    ZAcceptance,
    build_remedies,
    check_remedy_arguments,
)
from sb3_latent.rela.state_parts import has_state_parts


class ReLA(BFMAdaptationMixin, TD3):
    """Residual Latent Adaptation (paper Section 3.1, Algorithm 1): TD3 on the latent z of a frozen BFM, with the critic
    psi(s, a, z_r)^T w_r of the BFM plus a small residual critic (the update and the env: the module docstring).

    :param policy: ``"BFMPolicy"`` (:class:`~sb3_latent.rela.policies.ResidualLatentPolicy`).
    :param env: the task env (or id, or VecEnv), or a BFMLatentEnv / latent id (see the module docstring).
    :param bfm: the frozen BFM: a model, a checkpoint folder, a shipped model's name, or None (the latent env's or shipped).
    :param learning_rate: Adam learning rate of z (or the actor) and of the critic (paper: 1e-4).
    :param buffer_size: replay buffer size.
    :param warm_start_steps: steps of the frozen initial policy before any update (paper: 0 or 5000; no random actions).
    :param critic_warmup_steps: updates that train the critic alone first (:class:`~.remedies.CriticWarmup`).
    :param trust_region_min_cos: if set, z is kept where cos(z, z_r) >= this (:class:`~.remedies.TrustRegion`).
    :param z_acceptance: ``"full"`` or ``"base"``: undo a z step that lowers the critic's V (:class:`~.remedies.ZAcceptance`).
    :param z_acceptance_tol: the drop of V accepted (>= 0).
    :param residual_fit_step: scale each z step by the residual critic's fit (:class:`~.remedies.ResidualFitStep`).
    :param return_gate: deploy a new z only on the env's returns (:class:`~.remedies.ReturnGate`); one env.
    :param return_gate_episodes: the training episodes of each candidate of the gate (>= 1).
    :param return_gate_margin: the standard errors by which a candidate must beat the reference (>= 0; needs >= 2 episodes).
    :param return_gate_paired: each test of the gate a duel from shared reset states (:class:`~.remedies.PairedReturnGate`).
    :param batch_size: minibatch size.
    :param tau: Polyak rate of the critic targets.
    :param gamma: discount; default the BFM's, the only one consistent with psi^T w_r.
    :param train_freq: env steps between updates.
    :param gradient_steps: updates per ``train_freq`` (UTD ratio; paper sweep 1, 4, 8).
    :param action_noise: action-space exploration noise, e.g. ``NormalActionNoise(np.zeros(a), 0.2 * np.ones(a))``.
    :param replay_buffer_class: default :class:`~sb3_latent.rela.buffers.BaseValueReplayBuffer` (caches the BFM's values).
    :param replay_buffer_kwargs: its keyword arguments (e.g. ``cache_next_state_parts=False``).
    :param optimize_memory_usage: SB3's memory-efficient replay buffer.
    :param policy_delay: updates per actor step (actor update frequency; paper sweep 1, 4).
    :param target_policy_noise: std of TD3's target smoothing noise on pi_z(s').
    :param target_noise_clip: clip of that noise.
    :param z_init: ``"zero_shot"`` (z = z_r) or ``"random"`` (no-I: a latent from the prior).
    :param residual_critic: frozen psi^T w_r + residual 2x64 MLP (True) or a 2x1024 critic from scratch (no-R).
    :param adapt: ``"z"`` (ReLA) or ``"actor"`` (ReLA-a: train all weights of a copy of the BFM actor).
    :param stats_window_size: episodes averaged in the rollout logs.
    :param tensorboard_log: tensorboard folder.
    :param policy_kwargs: more arguments of the policy (e.g. ``critic_arch``; not adapt, residual_critic nor return_gate).
    :param verbose: verbosity.
    :param seed: seed of all generators (SB3's ``set_random_seed``).
    :param device: torch device.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"BFMPolicy": ResidualLatentPolicy}
    policy: ResidualLatentPolicy
    #: The remedies (:mod:`sb3_latent.rela.remedies`), ``None`` where off; built from the arguments in :meth:`_setup_model`.
    critic_warmup: CriticWarmup | None
    trust_region: TrustRegion | None
    acceptance: ZAcceptance | None
    fit_step: ResidualFitStep | None
    gate: BaseReturnGate | None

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
        ints = dict(buffer_size=buffer_size, batch_size=batch_size, gradient_steps=gradient_steps, policy_delay=policy_delay)
        bools = dict(residual_critic=residual_critic, optimize_memory_usage=optimize_memory_usage)
        check_argument_types(type(self).__name__, ints=ints, bools=bools)
        self.critic_warmup_steps, self.trust_region_min_cos = critic_warmup_steps, trust_region_min_cos
        self.z_acceptance, self.z_acceptance_tol, self.residual_fit_step = z_acceptance, z_acceptance_tol, residual_fit_step
        self.return_gate, self.return_gate_episodes = return_gate, return_gate_episodes
        self.return_gate_margin, self.return_gate_paired = return_gate_margin, return_gate_paired
        check_remedy_arguments(type(self).__name__, vars(self), adapt, residual_critic, z_init, policy_kwargs)
        env, _, latent = split_env(env)
        self._prepare(env if _init_setup_model else None, bfm, latent, z_init, warm_start_steps)
        gamma = float(self.bfm.config.discount) if gamma is None and isinstance(self.bfm, BaseBFM) else gamma
        self._nonfinite_skips = {"critic": 0, "actor": 0}
        policy_kwargs = dict(adapt=adapt, residual_critic=residual_critic, return_gate=return_gate, **(policy_kwargs or {}))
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
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=_init_setup_model,
        )

    def _setup_model(self) -> None:
        """The mixin's, then the remedies, built from their arguments (the attributes named as ReLA's arguments, which
        the zip holds too), resuming the state of those a loaded zip holds."""
        super()._setup_model()
        vars(self).update(build_remedies(vars(self)))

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
            actor_step = delayed_step and (self.critic_warmup is None or self.critic_warmup.allows_actor_step(self._n_updates))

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
            if base_values is None and self.fit_step is not None:  # computed once: q_values and the fit both need it
                with th.no_grad():
                    base_values = policy.base_q(data.observations, data.actions)
            current_q = policy.q_values(data.observations, data.actions, base_values)
            critic_loss = sum(F.mse_loss(q, target_q) for q in current_q)
            assert isinstance(critic_loss, th.Tensor)
            critic_stepped = self._optimizer_step("critic", self.critic.optimizer, critic_loss)
            if critic_stepped:
                critic_losses.append(critic_loss.item())

            if actor_step and critic_stepped:  # never move z on a critic that could not learn from this batch
                objective = policy.actor_objective(data.next_observations, next_actions, next_base)
                actor_loss = -objective
                keep_z = self.acceptance is not None or self.fit_step is not None
                z_before = self.actor.z.detach().clone() if keep_z else None
                if self._optimizer_step("actor", self.actor.optimizer, actor_loss):
                    if self.fit_step is not None:
                        z_step_scales.append(self.fit_step.scale(self.actor.z, z_before, base_values, current_q[0], target_q))
                    self.actor.after_step()
                    if self.trust_region is not None:
                        self.trust_region.project(self.actor.z, policy.z_r)
                    if self.acceptance is not None:
                        self.acceptance.judge(policy, z_before, objective, next_base, data.next_observations, next_state_parts)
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
        if self.acceptance is not None:
            self.logger.record("train/z_rejected", self.acceptance.rejections)
        if self.gate is not None:
            self.gate.record(self.logger, self.policy)
        if z_step_scales:
            self.logger.record("train/z_step_scale", np.mean(z_step_scales))
        self._record_adaptation()

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        """SB3's; with the return gate, the env is checked and a ``learn`` that resets it starts the gate."""
        if self.gate is not None:
            self.gate.check_env(self.env, self.n_envs)
        fresh_env = reset_num_timesteps or self._last_obs is None
        setup = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if self.gate is not None and fresh_env:
            self.gate.start(self.policy, self._reset_env)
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
        """The mixin's; then, with the return gate, an episode's end is passed to the gate with the Monitor's return of
        the episode (the env's rewards, before any VecNormalize)."""
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        if self.gate is not None and dones[0] and "episode" in infos[0]:
            self.gate.end_episode(float(infos[0]["episode"]["r"]), self.policy, self._reset_env)

    def _reset_env(self, seed: int) -> None:
        """Reset the (single) env from reset seed ``seed``, as the next episode's start."""
        assert self.env is not None
        self.env.seed(seed)
        self._last_obs = self.env.reset()  # type: ignore[assignment]
        if self._vec_normalize_env is not None:
            self._last_original_obs = self._vec_normalize_env.get_original_obs()

    @property
    def z(self) -> np.ndarray:
        """The latent the model deploys: the trained z, or with the return gate the deployed latent."""
        latent = self.policy.z_deployed if self.gate is not None else self.actor.z
        return latent.detach().cpu().numpy().copy()

    @property
    def w_r(self) -> np.ndarray:
        """The task's reward weights (regression scale), used by the frozen base critic."""
        return self.policy.w_r.cpu().numpy().copy()
