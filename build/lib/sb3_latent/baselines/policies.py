"""The policy of the TD3 baselines: SB3's TD3 policy whose actor is a copy of the BFM actor."""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.td3.policies import TD3Policy

from sb3_latent.bfm.base import BaseBFM
from sb3_latent.common.policies import SCRATCH_CRITIC_ARCH, BFMActor


class ZeroShotTD3Policy(TD3Policy):
    """SB3's TD3 policy whose actor (and target actor) is a trainable copy of the BFM actor
    (:class:`BFMActor`), started at pi_{z_r}; the critic is TD3's, trained from scratch.

    :param z_dim: latent dimension d of the BFM.
    :param actor_hidden_dim: hidden width of the BFM actor.
    :param actor_embedding_dim: embedding width of the BFM actor.
    :param actor_arch: the BFM's ``actor_arch()`` where its actor is not an ActorNetwork (see :class:`BFMActor`).
    :param net_arch: the critic's hidden layers (default 2x1024, paper appendix); the
        actor's architecture is the BFM's.
    :param kwargs: the other arguments of :class:`~stable_baselines3.td3.policies.TD3Policy`.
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
        super().__init__(
            observation_space, action_space, lr_schedule, net_arch=net_arch or list(SCRATCH_CRITIC_ARCH), **kwargs
        )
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
