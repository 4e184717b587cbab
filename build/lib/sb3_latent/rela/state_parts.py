"""The state-only parts of pi_z(s) and psi(s, ., z_r), which ReLA's replay buffer stores once per state.

With the BFM's weights frozen, what pi_z(s) computes before z enters and what psi(s, a, z_r)
computes before a enters are functions of s alone. For a :class:`~sb3_latent.bfm.two_tower.TwoTowerBFM`
(the paper's architecture: separate (s, z) and (s, a) towers, concatenated before a head) this
module splits the first layers' matmuls at the concatenation: an update then only runs the
z-dependent rest of pi_z(s') and the action-dependent rest of psi(s', pi_z(s'), z_r), with the
same maths. A BFM of another architecture has no such parts (:func:`has_state_parts` is false):
ReLA then calls its ``act`` and ``q_value`` whole.
"""

from __future__ import annotations

import torch
from torch.nn import functional as F

from sb3_latent.bfm.base import BaseBFM
from sb3_latent.bfm.nn import ActorNetwork, ForwardNetwork, project_to_sphere
from sb3_latent.bfm.two_tower import TwoTowerBFM


def has_state_parts(bfm: BaseBFM) -> bool:
    """Whether ``bfm``'s networks split into the parts of this module."""
    return isinstance(bfm, TwoTowerBFM)


def actor_observation_part(actor: ActorNetwork, obs: torch.Tensor) -> torch.Tensor:
    """What of ``actor(obs, z)`` does not depend on z, ``[batch, 2 * hidden]``: the observation's
    share of the z-tower's first pre-activation and of the head's first pre-activation (through
    the s-tower)."""
    sz_first, head_first = actor.embed_sz[0], actor.head[0]
    sz_pre = F.linear(obs, sz_first.weight[:, : obs.shape[-1]], sz_first.bias)
    s = actor.embed_s(obs)
    head_pre = F.linear(s, head_first.weight[:, : s.shape[-1]], head_first.bias)
    return torch.cat([sz_pre, head_pre], dim=-1)


def actor_from_observation_part(actor: ActorNetwork, observation_part: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """``actor(obs, z)`` given :func:`actor_observation_part` of ``obs`` (equal up to rounding);
    ``z`` is ``[d]`` (one latent for the batch) or ``[batch, d]``."""
    sz_first, head_first = actor.embed_sz[0], actor.head[0]
    sz_pre, head_pre = observation_part.chunk(2, dim=-1)
    obs_dim = sz_first.in_features - z.shape[-1]
    sz = sz_pre + F.linear(project_to_sphere(z), sz_first.weight[:, obs_dim:])
    for layer in list(actor.embed_sz)[1:]:  # not embed_sz[1:], which builds a new Sequential per call
        sz = layer(sz)
    hidden = F.relu(head_pre + F.linear(sz, head_first.weight[:, head_first.in_features - sz.shape[-1] :]))
    return torch.tanh(actor.head[2](hidden))


def successor_latent_part(network: ForwardNetwork, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """The part of the head's first pre-activation of ``network(obs, a, z)`` that does not depend
    on the action, ``W_sz embed_sz(s, z) + b``, ``[heads, batch, hidden]``; ``z`` is ``[batch, d]``."""
    first = network.head[0]
    sz = network.embed_sz(torch.cat([obs, project_to_sphere(z)], dim=-1))
    return torch.baddbmm(first.bias, sz, first.weight[:, sz.shape[-1] :])


def value_from_latent_part(
    network: ForwardNetwork, latent_part: torch.Tensor, obs: torch.Tensor, action: torch.Tensor, reward_weights: torch.Tensor
) -> torch.Tensor:
    """``network.value(obs, action, z, reward_weights)`` given :func:`successor_latent_part` of
    ``(obs, z)`` (equal up to rounding), ``[heads, batch, 1]``: only the action tower and the
    rest of the head are evaluated."""
    sa = network.embed_sa(torch.cat([obs, action], dim=-1))
    hidden = F.relu(torch.baddbmm(latent_part, sa, network.head[0].weight[:, : sa.shape[-1]]))
    return network.value_output(hidden, reward_weights)
