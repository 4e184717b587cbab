"""The policy parts that ReLA and the TD3 baselines share: the trainable copy of a BFM actor,
the critic sizes of the paper, and how a frozen BFM is attached to a policy without becoming
one of its submodules (so that neither ``state_dict``, ``.to(device)`` nor the optimisers see it).
"""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn

from sb3_latent.bfm.base import BaseBFM
from sb3_latent.bfm.metamotivo import MetaMotivoModel, MetaMotivoPolicy
from sb3_latent.bfm.nn import ActorNetwork
from sb3_latent.bfm.two_tower import TwoTowerBFM

#: Critic trained from scratch (no-R, TD3 baselines): 2 layers of 1024 (paper appendix).
SCRATCH_CRITIC_ARCH = [1024, 1024]


def attach_bfm(module: nn.Module, bfm: BaseBFM) -> None:
    """Keep a reference to ``bfm`` on ``module`` without registering it as a submodule."""
    object.__setattr__(module, "_bfm", bfm)


def attached_bfm(module: nn.Module) -> BaseBFM:
    bfm = module.__dict__.get("_bfm")
    if bfm is None:
        raise RuntimeError(
            f"{type(module).__name__} has no BFM attached: call set_bfm(bfm) first "
            "(the algorithm does it; a policy loaded on its own needs it too)"
        )
    return bfm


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
        hidden_dim: int | None,
        embedding_dim: int | None,
        actor_arch: dict[str, Any] | None = None,
    ) -> None:
        if actor_arch is None and (hidden_dim is None or embedding_dim is None):
            raise ValueError(
                "BFMActor copies a BFM actor of the paper's architecture (ActorNetwork) or one with an actor_arch(): "
                "this BFM has neither, so its actor's weights cannot be trained (adapt='actor', TD3(I)); adapt its latent z "
                "instead"
            )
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
        if not isinstance(bfm, TwoTowerBFM) and not hasattr(bfm, "actor_arch"):
            raise ValueError(f"BFMActor copies an ActorNetwork or an actor_arch() actor: {type(bfm).__name__} has neither")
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
    if actor_arch.get("kind") != MetaMotivoModel.kind:
        raise ValueError(
            f"actor_arch of kind {actor_arch.get('kind')!r}: only {MetaMotivoModel.kind!r} actors are built from an actor_arch"
        )
    return MetaMotivoPolicy.build(obs_dim, action_dim, z_dim, actor_arch["actor"], actor_arch["norm_obs"])


def bfm_actor_kwargs(bfm: BaseBFM) -> dict[str, Any]:
    """The architecture of ``bfm``'s actor, as policy kwargs (plain values, saved with the model):
    an :class:`~sb3_latent.bfm.nn.ActorNetwork`'s widths, or the ``actor_arch()`` of a BFM that has
    one; the widths are ``None`` for a BFM with neither (:class:`BFMActor` refuses it)."""
    if hasattr(bfm, "actor_arch"):
        arch = bfm.actor_arch()
        hidden = arch["actor"]["hidden_dim"]
        return {"z_dim": bfm.z_dim, "actor_hidden_dim": hidden, "actor_embedding_dim": hidden // 2, "actor_arch": arch}
    if isinstance(bfm, TwoTowerBFM):
        return {"z_dim": bfm.z_dim, "actor_hidden_dim": bfm.config.hidden_dim, "actor_embedding_dim": bfm.config.embedding_dim}
    return {"z_dim": bfm.z_dim, "actor_hidden_dim": None, "actor_embedding_dim": None}
