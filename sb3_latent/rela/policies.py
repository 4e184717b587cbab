"""Policies of ReLA and of the action-space baselines.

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
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.td3.policies import TD3Policy
from torch import nn

from sb3_latent.bfm.base import BaseBFM
from sb3_latent.bfm.nn import ActorNetwork, SoftUpdate, project_to_sphere

#: Residual critic of ReLA (paper appendix, "Algorithm Implementation": 2 layers of 64).
RESIDUAL_CRITIC_ARCH = [64, 64]
#: Critic trained from scratch (no-R, TD3 baselines): 2 layers of 1024.
SCRATCH_CRITIC_ARCH = [1024, 1024]
ADAPT_MODES = ("z", "actor")


def default_optimizer_kwargs(optimizer_class: type[th.optim.Optimizer], optimizer_kwargs: dict[str, Any] | None) -> dict[str, Any] | None:
    """Adam's fused kernel unless other arguments are given, as the BFM trainers use: the same
    update as SB3's default per-tensor loop, in one kernel per parameter group (measured side
    by side in ``benchmarks/fps.py``)."""
    if optimizer_kwargs is None and optimizer_class in (th.optim.Adam, th.optim.AdamW):
        return {"fused": True}
    return optimizer_kwargs


def _attach_bfm(module: nn.Module, bfm: BaseBFM) -> None:
    """Keep a reference to ``bfm`` on ``module`` without registering it as a submodule."""
    object.__setattr__(module, "_bfm", bfm)


def _attached_bfm(module: nn.Module) -> BaseBFM:
    bfm = module.__dict__.get("_bfm")
    if bfm is None:
        raise RuntimeError(
            f"{type(module).__name__} has no BFM attached: call set_bfm(bfm) first "
            "(the algorithm does it; a policy loaded on its own needs it too)"
        )
    return bfm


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
        _attach_bfm(self, bfm)

    def forward(self, obs: th.Tensor) -> th.Tensor:
        return _attached_bfm(self).act(obs.float(), self.z, deterministic=True)

    def forward_from_observation_part(self, observation_part: th.Tensor) -> th.Tensor:
        """``forward(obs)`` from the BFM's ``act_observation_part(obs)`` (stored by ReLA's buffer)."""
        return _attached_bfm(self).act_from_observation_part(observation_part, self.z)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self(observation)

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [self.z]

    def after_step(self) -> None:
        """Project z back onto the sqrt(d) sphere after a gradient step."""
        with th.no_grad():
            self.z.copy_(project_to_sphere(self.z))


class BFMActor(BasePolicy):
    """A trainable copy of the BFM actor network with its latent z fixed (a buffer).

    Initialised by :meth:`copy_from` with the BFM actor's weights and z = z_r, it starts as
    the zero-shot policy pi_{z_r}; every weight of the network is then trained (TD3(I),
    warm-start TD3, ReLA-a: search space "a" of paper Table 5).

    :param observation_space: observation space of the task env.
    :param action_space: action space of the task env.
    :param z_dim: latent dimension d of the BFM.
    :param hidden_dim: hidden width of the BFM actor.
    :param embedding_dim: embedding width of the BFM actor.
    :param actor_arch: for a BFM whose actor is not :class:`~sb3_latent.bfm.nn.ActorNetwork`, its
        ``actor_arch()`` (plain JSON values; e.g. Meta Motivo's), which builds the network instead.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        z_dim: int,
        hidden_dim: int,
        embedding_dim: int,
        actor_arch: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(observation_space, action_space, squash_output=True)
        self.z_dim, self.hidden_dim, self.embedding_dim, self.actor_arch = z_dim, hidden_dim, embedding_dim, actor_arch
        obs_dim, action_dim = spaces.flatdim(observation_space), get_action_dim(action_space)
        if actor_arch is None:
            self.net: nn.Module = ActorNetwork(obs_dim, action_dim, z_dim, hidden_dim, embedding_dim)
        else:
            self.net = build_actor(obs_dim, action_dim, z_dim, actor_arch)
        self.register_buffer("z", th.zeros(z_dim))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(z_dim=self.z_dim, hidden_dim=self.hidden_dim, embedding_dim=self.embedding_dim, actor_arch=self.actor_arch)
        return data

    def copy_from(self, bfm: BaseBFM, z: th.Tensor) -> None:
        """Load the BFM actor's weights and fix the latent to ``z`` (on the sqrt(d) sphere)."""
        self.net.load_state_dict(bfm.actor.state_dict())
        with th.no_grad():
            self.z.copy_(z)

    def forward(self, obs: th.Tensor) -> th.Tensor:
        obs = obs.float()
        return self.net(obs, self.z.expand(obs.shape[0], -1))

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self(observation)

    def trainable_parameters(self) -> list[nn.Parameter]:
        return list(self.net.parameters())

    def after_step(self) -> None:
        """Nothing to do: the weights are unconstrained."""


def build_actor(obs_dim: int, action_dim: int, z_dim: int, actor_arch: dict[str, Any]) -> nn.Module:
    """A fresh actor network of the architecture ``actor_arch`` (a BFM's ``actor_arch()``)."""
    from sb3_latent.bfm.metamotivo import MetaMotivoModel, MetaMotivoPolicy

    if actor_arch.get("kind") != MetaMotivoModel.kind:
        raise ValueError(
            f"actor_arch of kind {actor_arch.get('kind')!r}: only {MetaMotivoModel.kind!r} actors are built from an actor_arch"
        )
    return MetaMotivoPolicy.build(obs_dim, action_dim, z_dim, actor_arch["actor"], actor_arch["norm_obs"])


def bfm_actor_kwargs(bfm: BaseBFM) -> dict[str, Any]:
    """The architecture of ``bfm``'s actor, as policy kwargs (plain values, saved with the model)."""
    if hasattr(bfm, "actor_arch"):
        arch = bfm.actor_arch()
        hidden = arch["actor"]["hidden_dim"]
        return {"z_dim": bfm.z_dim, "actor_hidden_dim": hidden, "actor_embedding_dim": hidden // 2, "actor_arch": arch}
    return {"z_dim": bfm.z_dim, "actor_hidden_dim": bfm.config.hidden_dim, "actor_embedding_dim": bfm.config.embedding_dim}


class ResidualLatentPolicy(BasePolicy):
    """ReLA's policy: an actor on the BFM's policy space and the residual critic.

    Critic (paper eq. (3)): Q(s, a) = psi(s, a, z_r)^T w_r + Q_res_k(s, a; theta), k = 1, 2,
    where the base term uses the frozen successor features at the zero-shot latent z_r and the
    reward weights w_r (README.md, "Two vectors": w_r, not z_r), and Q_res is a small twin
    MLP with target copies. With ``residual_critic=False`` (no-R) the critic is a plain twin
    TD3 critic trained from scratch and :meth:`base_q` is not used.

    :param observation_space: observation space of the task env.
    :param action_space: action space of the task env.
    :param lr_schedule: learning-rate schedule of both optimisers.
    :param z_dim: latent dimension d of the BFM.
    :param actor_hidden_dim: hidden width of the BFM actor (used by ``adapt="actor"``).
    :param actor_embedding_dim: embedding width of the BFM actor (used by ``adapt="actor"``).
    :param actor_arch: the BFM's ``actor_arch()`` where its actor is not an ActorNetwork (see :class:`BFMActor`).
    :param adapt: ``"z"``: search the latent z through the frozen BFM actor (ReLA);
        ``"actor"``: train all weights of a copy of the BFM actor (ReLA-a).
    :param residual_critic: frozen psi^T w_r plus a residual MLP (True) or a critic from
        scratch (False, no-R).
    :param critic_arch: hidden layers of each critic MLP; default 2x64 for the residual
        critic, 2x1024 for one from scratch.
    :param n_critics: number of critic heads (TD3: 2).
    :param activation_fn: activation of the critic MLPs.
    :param optimizer_class: optimiser of the actor and the critic.
    :param optimizer_kwargs: extra optimiser arguments (besides the learning rate); default
        ``{"fused": True}`` for Adam (:func:`default_optimizer_kwargs`).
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
        actor_hidden_dim: int,
        actor_embedding_dim: int,
        actor_arch: dict[str, Any] | None = None,
        adapt: str = "z",
        residual_critic: bool = True,
        critic_arch: list[int] | None = None,
        n_critics: int = 2,
        activation_fn: type[nn.Module] = nn.ReLU,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
    ) -> None:
        if adapt not in ADAPT_MODES:
            raise ValueError(f"adapt={adapt!r}: expected one of {ADAPT_MODES}")
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=default_optimizer_kwargs(optimizer_class, optimizer_kwargs),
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
        # Gathered once: the Polyak step and the actor step's requires_grad switches run at every
        # update, the training-mode switch at every env step (a module added after _build would
        # be missed by the latter).
        self.critic_parameters = list(self.critic.parameters())
        self._mode_modules = [*self.actor.modules(), *self.critic.modules()]
        self.critic_soft_update = SoftUpdate((self.critic_target, self.critic))
        self.actor.optimizer = self.optimizer_class(self.actor.trainable_parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)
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
        _attach_bfm(self, bfm)
        if isinstance(self.actor, LatentActor):
            self.actor.set_bfm(bfm)

    @property
    def bfm(self) -> BaseBFM:
        return _attached_bfm(self)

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
        else:
            self.actor.copy_from(self.bfm, z_init)

    def base_q(self, obs: th.Tensor, action: th.Tensor, successor_part: th.Tensor | None = None) -> th.Tensor:
        """The frozen base critic psi(s, a, z_r)^T w_r (paper eq. (3)), shape ``[n, 1]``.

        :param successor_part: the stored ``"successor"`` part of ``obs`` from
            :meth:`next_state_parts`, if at hand (same value, less work).
        """
        if successor_part is None:
            value = self.bfm.q_value(obs.float(), action, self.z_r, self.w_r)
        else:
            value = self.bfm.q_value_from_latent_part(successor_part.transpose(0, 1), obs.float(), action, self.w_r)
        return value.unsqueeze(-1)

    def next_state_parts(self, obs: th.Tensor) -> dict[str, th.Tensor]:
        """The parts of pi_z(s) and psi(s, ., z_r) that depend on s alone while the BFM is
        frozen, rows first, for ReLA's buffer to store once per next state:
        ``"actor"`` (with ``adapt="z"``: the weights are frozen, only z moves) and
        ``"successor"`` (with the residual critic; ``[n, heads, k]``)."""
        parts = {}
        if isinstance(self.actor, LatentActor):
            parts["actor"] = self.bfm.act_observation_part(obs.float())
        if self.residual_critic:
            parts["successor"] = self.bfm.successor_latent_part(obs.float(), self.z_r).transpose(0, 1)
        return parts

    # -- SB3 policy API ------------------------------------------------------------------
    def forward(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(observation, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        # pi_z is deterministic; exploration noise is added in action space by the algorithm.
        return self.actor(observation)

    def set_training_mode(self, mode: bool) -> None:
        # SB3 calls this before every action and every update, so the mode flips twice per env
        # step: rather than nn.Module.train(), which recurses through the module tree at each
        # call, the flags of the actor's and the critic's modules (gathered once in _build) are
        # set directly.
        if mode != self.training:
            for module in self._mode_modules:
                module.training = mode
            self.training = mode


class ZeroShotTD3Policy(TD3Policy):
    """SB3's TD3 policy whose actor (and target actor) is a trainable copy of the BFM actor
    (:class:`BFMActor`), started at pi_{z_r}; the critic is TD3's, trained from scratch.

    :param z_dim: latent dimension d of the BFM.
    :param actor_hidden_dim: hidden width of the BFM actor.
    :param actor_embedding_dim: embedding width of the BFM actor.
    :param actor_arch: the BFM's ``actor_arch()`` where its actor is not an ActorNetwork (see :class:`BFMActor`).
    :param net_arch: the critic's hidden layers (default 2x1024, paper appendix); the
        actor's architecture is the BFM's.
    :param kwargs: the other arguments of :class:`~stable_baselines3.td3.policies.TD3Policy`;
        ``optimizer_kwargs`` defaults to ``{"fused": True}`` for Adam (:func:`default_optimizer_kwargs`).
    """

    actor: BFMActor
    actor_target: BFMActor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        z_dim: int,
        actor_hidden_dim: int,
        actor_embedding_dim: int,
        actor_arch: dict[str, Any] | None = None,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        **kwargs: Any,
    ) -> None:
        self.z_dim, self.actor_hidden_dim, self.actor_embedding_dim = z_dim, actor_hidden_dim, actor_embedding_dim
        self.actor_arch = actor_arch
        optimizer_class = kwargs.setdefault("optimizer_class", th.optim.Adam)
        kwargs["optimizer_kwargs"] = default_optimizer_kwargs(optimizer_class, kwargs.get("optimizer_kwargs"))
        super().__init__(observation_space, action_space, lr_schedule, net_arch=net_arch or list(SCRATCH_CRITIC_ARCH), **kwargs)
        self.register_buffer("z_r", th.zeros(z_dim))

    def make_actor(self, features_extractor: Any = None) -> BFMActor:
        return BFMActor(
            self.observation_space,
            self.action_space,
            self.z_dim,
            self.actor_hidden_dim,
            self.actor_embedding_dim,
            self.actor_arch,
        ).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            z_dim=self.z_dim,
            actor_hidden_dim=self.actor_hidden_dim,
            actor_embedding_dim=self.actor_embedding_dim,
            actor_arch=self.actor_arch,
        )
        return data

    def init_adaptation(self, bfm: BaseBFM, z_r: th.Tensor, z_init: th.Tensor) -> None:
        """Start actor and target actor as pi_{z_init} (z_init = z_r unless no-I)."""
        with th.no_grad():
            self.z_r.copy_(z_r)
        self.actor.copy_from(bfm, z_init)
        self.actor_target.load_state_dict(self.actor.state_dict())
