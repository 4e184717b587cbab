"""What FB, HILP and PSM share: the paper's two-tower networks behind ``act`` and ``successor_features``."""

from __future__ import annotations

import abc

import torch

from sb3_latent.bfm.base import BaseBFM, TensorLike
from sb3_latent.bfm.nn import ActorNetwork, ForwardNetwork


class TwoTowerBFM(BaseBFM):
    """A BFM whose policy is an :class:`~sb3_latent.bfm.nn.ActorNetwork` pi(s, z) and whose
    successor features are a twin :class:`~sb3_latent.bfm.nn.ForwardNetwork` (F for FB, psi for
    HILP and PSM; paper appendix, "FB architecture"). Subclasses build both networks and
    implement ``features`` and ``reward_weights``.

    ``act(deterministic=False)`` adds TD3's clipped Gaussian noise of std ``config.actor_noise``
    (clip ``config.actor_noise_clip``).
    """

    #: The latent-conditioned policy network pi(s, z).
    actor: ActorNetwork

    @property
    @abc.abstractmethod
    def successor_network(self) -> ForwardNetwork:
        """The network behind :meth:`successor_features` (``[heads, batch, d]``; psi is the mean of the heads)."""

    def act(self, obs: TensorLike, z: TensorLike, deterministic: bool = True) -> torch.Tensor:
        action = self.actor(*self._obs_and_z(obs, z))
        if deterministic:
            return action
        noise = (torch.randn_like(action) * self.config.actor_noise).clamp(
            -self.config.actor_noise_clip, self.config.actor_noise_clip
        )
        return (action + noise).clamp(-1.0, 1.0)

    def successor_features(self, obs: TensorLike, action: TensorLike, z: TensorLike) -> torch.Tensor:
        obs, z = self._obs_and_z(obs, z)
        return self.successor_network(obs, self._action(action, len(obs)), z).mean(0)

    def q_value(self, obs: TensorLike, action: TensorLike, z: TensorLike, reward_weights: TensorLike) -> torch.Tensor:
        """:meth:`BaseBFM.q_value` with the dot product with w_r taken inside the successor
        network's output layer (:meth:`~sb3_latent.bfm.nn.ForwardNetwork.value`): the same
        number up to rounding, without the ``[hidden, d]`` output matmul."""
        obs, z = self._obs_and_z(obs, z)
        value = self.successor_network.value(obs, self._action(action, len(obs)), z, self._reward_weights(reward_weights))
        return value.mean(0).squeeze(-1)
