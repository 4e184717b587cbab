"""ReLA's policy: the latent actor pi_z and the residual critic, with ReLA's equations as methods.

The frozen BFM is never a submodule of these policies: it is attached with :meth:`set_bfm`
after construction, so neither the policy's ``state_dict`` (what ``save`` writes) nor
``.to(device)`` nor the optimisers see its weights. Only what adaptation learns or needs to
reproduce a prediction is in the ``state_dict``: the latent z (or the actor copy), the critics,
and the task vectors z_r and w_r.
"""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy, ContinuousCritic
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_latent.bfm.base import BaseBFM
from sb3_latent.bfm.nn import SoftUpdate, project_to_sphere
from sb3_latent.common.policies import SCRATCH_CRITIC_ARCH, BFMActor, attach_bfm, attached_bfm
from sb3_latent.rela.state_parts import (
    actor_from_observation_part,
    actor_observation_part,
    has_state_parts,
    successor_latent_part,
    value_from_latent_part,
)

#: Residual critic of ReLA (paper appendix, "Algorithm Implementation": 2 layers of 64).
RESIDUAL_CRITIC_ARCH = [64, 64]
ADAPT_MODES = ("z", "actor")


class LatentActor(BasePolicy):
    """ReLA's actor: the frozen BFM policy pi_z with a single, state-independent latent z.

    z (a parameter of shape ``[d]``, on the sqrt(d) sphere) is the only trainable tensor: the
    actor step of paper eq. (4) moves z, :meth:`after_step` projects it back onto the sphere.

    :param observation_space: observation space of the task env.
    :param action_space: action space of the task env.
    :param z_dim: latent dimension d of the BFM.
    """

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Box, z_dim: int) -> None:
        super().__init__(observation_space, action_space, squash_output=True)
        self.z_dim = z_dim
        self.z = nn.Parameter(th.zeros(z_dim))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(z_dim=self.z_dim)
        return data

    def set_bfm(self, bfm: BaseBFM) -> None:
        attach_bfm(self, bfm)

    def forward(self, obs: th.Tensor, z: th.Tensor | None = None) -> th.Tensor:
        """pi_z(obs) at the trained latent ``self.z``, or at ``z`` if given (ReLA's ``return_gate``
        acts with other latents)."""
        return attached_bfm(self).act(obs.float(), self.z if z is None else z, deterministic=True)

    def forward_from_observation_part(self, observation_part: th.Tensor) -> th.Tensor:
        """``forward(obs)`` from the stored :func:`~sb3_latent.rela.state_parts.actor_observation_part` of ``obs``."""
        return actor_from_observation_part(attached_bfm(self).actor, observation_part, self.z)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self(observation)

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [self.z]

    def after_step(self) -> None:
        """Project z back onto the sqrt(d) sphere after a gradient step."""
        with th.no_grad():
            self.z.copy_(project_to_sphere(self.z))


class ResidualLatentPolicy(BasePolicy):
    """ReLA's policy: an actor on the BFM's policy space and the residual critic.

    Critic (paper eq. (3)): Q(s, a) = psi(s, a, z_r)^T w_r + Q_res_k(s, a; theta), k = 1, 2,
    where the base term uses the frozen successor features at the zero-shot latent z_r and the
    reward weights w_r (not z_r), and Q_res is a small twin MLP with target copies. With
    ``residual_critic=False`` (no-R) the critic is a plain twin TD3 critic trained from scratch
    and :meth:`base_q` is not used. ReLA's equations are methods: :meth:`q_values`,
    :meth:`td_target`, :meth:`actor_objective`.

    :param observation_space: observation space of the task env.
    :param action_space: action space of the task env.
    :param lr_schedule: learning-rate schedule of both optimisers.
    :param z_dim: latent dimension d of the BFM.
    :param actor_hidden_dim: hidden width of the BFM actor (needed by ``adapt="actor"`` only).
    :param actor_embedding_dim: embedding width of the BFM actor (needed by ``adapt="actor"`` only).
    :param actor_arch: the BFM's ``actor_arch()`` where its actor is not an ActorNetwork (see
        :class:`~sb3_latent.common.policies.BFMActor`).
    :param adapt: ``"z"``: search the latent z through the frozen BFM actor (ReLA);
        ``"actor"``: train all weights of a copy of the BFM actor (ReLA-a).
    :param residual_critic: frozen psi^T w_r plus a residual MLP (True) or a critic from
        scratch (False, no-R).
    :param return_gate: ReLA's ``return_gate``: two more latents, ``z_deployed`` (the one
        :meth:`predict` acts with when ``deterministic=True``) and ``z_behaviour`` (the one it acts
        with otherwise, i.e. while SB3 collects), which the gate sets
        (:class:`~sb3_latent.rela.remedies.BaseReturnGate`); without it both are the trained z.
        Only with ``adapt="z"``.
    :param critic_arch: hidden layers of each critic MLP; default 2x64 for the residual
        critic, 2x1024 for one from scratch.
    :param n_critics: number of critic heads (TD3: 2).
    :param activation_fn: activation of the critic MLPs.
    :param optimizer_class: optimiser of the actor and the critic.
    :param optimizer_kwargs: extra optimiser arguments (besides the learning rate).
    :param normalize_images: SB3's flag, kept so that :meth:`save` / :meth:`load` of the policy
        alone round-trip (the observations here are never images).
    """

    actor: LatentActor | BFMActor
    critic: ContinuousCritic
    critic_target: ContinuousCritic

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        z_dim: int,
        actor_hidden_dim: int | None = None,
        actor_embedding_dim: int | None = None,
        actor_arch: dict[str, Any] | None = None,
        adapt: str = "z",
        residual_critic: bool = True,
        return_gate: bool = False,
        critic_arch: list[int] | None = None,
        n_critics: int = 2,
        activation_fn: type[nn.Module] = nn.ReLU,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
    ) -> None:
        if adapt not in ADAPT_MODES:
            raise ValueError(f"adapt={adapt!r}: expected one of {ADAPT_MODES}")
        if return_gate and adapt != "z":
            raise ValueError(f"return_gate acts with latents: only with adapt='z', got adapt={adapt!r}")
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=normalize_images,
            squash_output=True,
        )
        self.z_dim, self.actor_hidden_dim, self.actor_embedding_dim = z_dim, actor_hidden_dim, actor_embedding_dim
        self.actor_arch = actor_arch
        self.adapt = adapt
        self.residual_critic = residual_critic
        self.critic_arch = list(critic_arch or (RESIDUAL_CRITIC_ARCH if residual_critic else SCRATCH_CRITIC_ARCH))
        self.n_critics = n_critics
        self.activation_fn = activation_fn
        self.register_buffer("z_r", th.zeros(z_dim))
        self.register_buffer("w_r", th.zeros(z_dim))
        self.return_gate = return_gate
        if return_gate:
            self.register_buffer("z_deployed", th.zeros(z_dim))
            self.register_buffer("z_behaviour", th.zeros(z_dim))
        self._build(lr_schedule)

    def _build(self, lr_schedule: Schedule) -> None:
        if self.adapt == "z":
            self.actor = LatentActor(self.observation_space, self.action_space, self.z_dim)
        else:
            self.actor = BFMActor(
                self.observation_space,
                self.action_space,
                self.z_dim,
                self.actor_hidden_dim,
                self.actor_embedding_dim,
                self.actor_arch,
            )
        self.critic = self._make_critic()
        self.critic_target = self._make_critic()
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.set_training_mode(False)
        # Gathered once: the Polyak step and the actor step's requires_grad switches run at every update.
        self.critic_parameters = list(self.critic.parameters())
        self.critic_soft_update = SoftUpdate((self.critic_target, self.critic))
        self.actor.optimizer = self.optimizer_class(
            self.actor.trainable_parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )
        self.critic.optimizer = self.optimizer_class(self.critic.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    def _make_critic(self) -> ContinuousCritic:
        features_extractor = self.make_features_extractor()
        return ContinuousCritic(
            self.observation_space,
            self.action_space,
            net_arch=self.critic_arch,
            features_extractor=features_extractor,
            features_dim=features_extractor.features_dim,
            activation_fn=self.activation_fn,
            n_critics=self.n_critics,
        )

    @property
    def actor_target(self) -> LatentActor | BFMActor:
        """The targets of paper Algorithm 1 use the current policy pi_z(s'): there is no
        separate target actor, this is the actor itself."""
        return self.actor

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            z_dim=self.z_dim,
            actor_hidden_dim=self.actor_hidden_dim,
            actor_embedding_dim=self.actor_embedding_dim,
            actor_arch=self.actor_arch,
            adapt=self.adapt,
            residual_critic=self.residual_critic,
            return_gate=self.return_gate,
            critic_arch=self.critic_arch,
            n_critics=self.n_critics,
            activation_fn=self.activation_fn,
            lr_schedule=self._dummy_schedule,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
        )
        return data

    # -- the frozen BFM ------------------------------------------------------------------
    def set_bfm(self, bfm: BaseBFM) -> None:
        """Attach the frozen BFM (not a submodule: its weights stay out of the state_dict)."""
        if bfm.z_dim != self.z_dim:
            raise ValueError(f"the BFM has z_dim {bfm.z_dim} but this policy was built for z_dim {self.z_dim}")
        attach_bfm(self, bfm)
        if isinstance(self.actor, LatentActor):
            self.actor.set_bfm(bfm)

    @property
    def bfm(self) -> BaseBFM:
        return attached_bfm(self)

    def init_adaptation(self, z_r: th.Tensor, w_r: th.Tensor, z_init: th.Tensor) -> None:
        """Set the task vectors and the starting latent ``z_init`` (on the sphere: z_r, or a
        random latent for no-I); with
        ``adapt="actor"`` also copy the BFM actor's weights into the trainable actor."""
        with th.no_grad():
            self.z_r.copy_(z_r)
            self.w_r.copy_(w_r)
        if isinstance(self.actor, LatentActor):
            with th.no_grad():
                self.actor.z.copy_(z_init)
                if self.return_gate:
                    self.z_deployed.copy_(z_init)
                    self.z_behaviour.copy_(z_init)
        else:
            self.actor.copy_from(self.bfm, z_init)

    # -- ReLA's equations ------------------------------------------------------------------
    def base_q(self, obs: th.Tensor, action: th.Tensor, successor_part: th.Tensor | None = None) -> th.Tensor:
        """The frozen base critic psi(s, a, z_r)^T w_r (paper eq. (3), ``eq:residual_decomposition``,
        with the reward weights w_r at regression scale in place of z_r), shape ``[n, 1]``.

        :param successor_part: the stored ``"successor"`` part of ``obs`` from
            :meth:`next_state_parts`, if at hand (same value, less work).
        """
        if successor_part is None:
            value = self.bfm.q_value(obs.float(), action, self.z_r, self.w_r)
        else:
            network = self.bfm.successor_network  # type: ignore[attr-defined]  (has_state_parts(bfm))
            value = (
                value_from_latent_part(network, successor_part.transpose(0, 1), obs.float(), action, self.w_r)
                .mean(0)
                .squeeze(-1)
            )
        return value.unsqueeze(-1)

    def next_state_parts(self, obs: th.Tensor) -> dict[str, th.Tensor]:
        """The parts of pi_z(s) and psi(s, ., z_r) that depend on s alone while the BFM is
        frozen (:mod:`sb3_latent.rela.state_parts`), rows first, for ReLA's buffer to store once
        per next state: ``"actor"`` (with ``adapt="z"``: the weights are frozen, only z moves)
        and ``"successor"`` (with the residual critic; ``[n, heads, k]``). Empty for a BFM
        without such parts."""
        bfm, parts = self.bfm, {}
        if not has_state_parts(bfm):
            return parts
        obs = obs.float()
        if isinstance(self.actor, LatentActor):
            parts["actor"] = actor_observation_part(bfm.actor, obs)  # type: ignore[attr-defined]
        if self.residual_critic:
            z_r = self.z_r.expand(obs.shape[0], -1)
            parts["successor"] = successor_latent_part(bfm.successor_network, obs, z_r).transpose(0, 1)  # type: ignore[attr-defined]
        return parts

    def q_values(self, obs: th.Tensor, actions: th.Tensor, base_values: th.Tensor | None = None) -> tuple[th.Tensor, ...]:
        """The twin critic (paper eq. (3), ``eq:residual_decomposition``):
        Q_k(s, a) = psi(s, a, z_r)^T w_r + Q_res_k(s, a; theta), k = 1, 2, each ``[n, 1]``
        (Q_k = Q_res_k alone with ``residual_critic=False``, no-R).

        :param base_values: psi(s, a, z_r)^T w_r of ``(obs, actions)`` cached by ReLA's replay
            buffer (:class:`~sb3_latent.rela.buffers.BaseValueReplayBuffer`); computed here when ``None``.
        """
        residuals = self.critic(obs, actions)
        if not self.residual_critic:
            return residuals
        if base_values is None:
            with th.no_grad():
                base_values = self.base_q(obs, actions)
        return tuple(base_values + q for q in residuals)

    def act_with_base_value(
        self, obs: th.Tensor, state_parts: dict[str, th.Tensor] | None = None
    ) -> tuple[th.Tensor, th.Tensor | None]:
        """a = pi_z(s) and its base value psi(s, a, z_r)^T w_r (``None`` with ``residual_critic=False``),
        differentiable in z where gradients are enabled: what both the TD target and the actor
        objective evaluate at the batch's next states s'.

        :param state_parts: the stored :meth:`next_state_parts` of ``obs``, if at hand (same values, less work).
        """
        parts = state_parts or {}
        actions = self.actor.forward_from_observation_part(parts["actor"]) if "actor" in parts else self.actor(obs)
        base = self.base_q(obs, actions, parts.get("successor")) if self.residual_critic else None
        return actions, base

    @th.no_grad()
    def td_target(
        self,
        rewards: th.Tensor,
        dones: th.Tensor,
        discounts: th.Tensor | float,
        next_obs: th.Tensor,
        next_actions: th.Tensor,
        next_base: th.Tensor | None,
        noise_std: float,
        noise_clip: float,
    ) -> th.Tensor:
        """The TD target of the critic (paper Algorithm 1, with TD3's clipped double Q and target smoothing):
        y = r + gamma (1 - d) (psi(s', a', z_r)^T w_r + min_k Q'_res_k(s', clip(a' + eps, -1, 1))),
        a' = pi_z(s'), eps ~ clip(N(0, noise_std^2), -noise_clip, noise_clip); ``[n, 1]``.

        :param discounts: gamma, or per-transition discounts ``[n, 1]``.
        :param next_actions: pi_z(s') (:meth:`act_with_base_value`).
        :param next_base: psi(s', pi_z(s'), z_r)^T w_r, or ``None`` (no-R).
        """
        noise = (th.randn_like(next_actions) * noise_std).clamp(-noise_clip, noise_clip)
        smoothed = (next_actions.detach() + noise).clamp(-1, 1)
        next_q = th.cat(self.critic_target(next_obs, smoothed), dim=1).min(dim=1, keepdim=True).values
        if next_base is not None:
            next_q = next_q + next_base.detach()
        return rewards + (1 - dones) * discounts * next_q

    def actor_objective(self, obs: th.Tensor, actions: th.Tensor, base_values: th.Tensor | None) -> th.Tensor:
        """What the actor step ascends in z (paper eq. (4), ``eq:latent_policy_update``):
        E_s[psi(s, pi_z(s), z_r)^T w_r + Q_res_1(s, pi_z(s))], a scalar. The gradient reaches z
        through ``actions`` and ``base_values`` (:meth:`act_with_base_value`); the critic's
        weights get none.

        :param actions: pi_z(s) of ``obs``, differentiable in z.
        :param base_values: psi(s, pi_z(s), z_r)^T w_r, differentiable in z, or ``None`` (no-R).
        """
        for param in self.critic_parameters:
            param.requires_grad_(False)
        q = self.critic.q1_forward(obs, actions)
        for param in self.critic_parameters:
            param.requires_grad_(True)
        if base_values is not None:
            q = q + base_values
        return q.mean()

    # -- SB3 policy API ------------------------------------------------------------------
    def forward(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(observation, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        # pi_z is deterministic; exploration noise is added in action space by the algorithm.
        if self.return_gate:
            return self.actor(observation, self.z_deployed if deterministic else self.z_behaviour)
        return self.actor(observation)

    def set_training_mode(self, mode: bool) -> None:
        """As SB3's TD3 policy: the actor and the critic switch, the critic targets stay in eval mode."""
        self.actor.set_training_mode(mode)
        self.critic.set_training_mode(mode)
        self.training = mode
