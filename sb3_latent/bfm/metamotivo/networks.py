"""The networks of a Meta Motivo model, written from the layout of its ``model.safetensors`` (not
from Meta Motivo's code, CC BY-NC, which is neither copied nor imported): every observation goes
through the frozen normaliser before every network; F and the critic are ensembles whose linear
weights are stored ``[n, in, out]``; B ends on the sqrt(d) sphere; the discriminator takes
``[z, obs]`` (z first). Module and parameter names are those of the files' keys.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from sb3_latent.bfm.nn import EnsembleLinear


class ObservationNormalizer(nn.Module):
    """The frozen observation normaliser: ``(x - mean) / sqrt(var + 1e-5)`` with the stored
    running statistics, in every mode (never updated, so a copy put in training mode by SB3
    behaves the same). Key names as BatchNorm1d's."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("running_mean", torch.zeros(dim))
        self.register_buffer("running_var", torch.ones(dim))
        self.register_buffer("num_batches_tracked", torch.tensor(0, dtype=torch.long))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.batch_norm(x, self.running_mean, self.running_var, None, None, False, 0.0, 1e-5)


class EnsembleLayerNorm(nn.Module):
    """Layer norm with one affine pair per ensemble member, weight and bias ``[n, 1, dim]``."""

    def __init__(self, n: int, dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(n, 1, dim))
        self.bias = nn.Parameter(torch.zeros(n, 1, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.layer_norm(x, x.shape[-1:], None, None, 1e-5) * self.weight + self.bias


def _linear(n: int, in_dim: int, out_dim: int) -> nn.Module:
    return nn.Linear(in_dim, out_dim) if n == 1 else EnsembleLinear(n, in_dim, out_dim)


def _layer_norm(n: int, dim: int) -> nn.Module:
    return nn.LayerNorm(dim) if n == 1 else EnsembleLayerNorm(n, dim)


class Block(nn.Module):
    """Layer norm -> linear (-> Mish): keys ``mlp.0`` (norm), ``mlp.1`` (linear)."""

    def __init__(self, n: int, in_dim: int, out_dim: int, activation: bool) -> None:
        super().__init__()
        self.mlp = nn.Sequential(_layer_norm(n, in_dim), _linear(n, in_dim, out_dim), *([nn.Mish()] if activation else []))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp(x)


class ResidualBlock(Block):
    """``x + Mish(linear(layer_norm(x)))``."""

    def __init__(self, n: int, dim: int) -> None:
        super().__init__(n, dim, dim, activation=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.mlp(x)


def embedding(n: int, in_dim: int, block: dict[str, Any]) -> nn.Sequential:
    """An input tower to ``hidden_dim / 2``: "simple" is linear, layer norm, tanh, then
    ``embedding_layers - 2`` ReLU layers and a last ReLU layer; "residual" is a Mish block,
    ``embedding_layers - 2`` residual blocks and a last Mish block."""
    hidden, layers = block["hidden_dim"], block.get("embedding_layers", 2)
    if block.get("model", "simple") == "residual":
        return nn.Sequential(
            Block(n, in_dim, hidden, True),
            *[ResidualBlock(n, hidden) for _ in range(layers - 2)],
            Block(n, hidden, hidden // 2, True),
        )
    modules: list[nn.Module] = [_linear(n, in_dim, hidden), _layer_norm(n, hidden), nn.Tanh()]
    for _ in range(layers - 2):
        modules += [_linear(n, hidden, hidden), nn.ReLU()]
    return nn.Sequential(*modules, _linear(n, hidden, hidden // 2), nn.ReLU())


def head(n: int, out_dim: int, block: dict[str, Any]) -> nn.Sequential:
    """The trunk after the two towers: ``hidden_layers`` ReLU layers then a linear output
    ("simple"), or ``hidden_layers`` residual blocks then a block without activation ("residual")."""
    hidden, layers = block["hidden_dim"], block.get("hidden_layers", 1)
    if block.get("model", "simple") == "residual":
        return nn.Sequential(*[ResidualBlock(n, hidden) for _ in range(layers)], Block(n, hidden, out_dim, False))
    modules: list[nn.Module] = []
    for _ in range(layers):
        modules += [_linear(n, hidden, hidden), nn.ReLU()]
    return nn.Sequential(*modules, _linear(n, hidden, out_dim))


class ForwardMap(nn.Module):
    """F(s, a, z) (and FB-CPR's critic, with ``out_dim`` 1): towers ``embed_z`` on ``[s, z]`` and
    ``embed_sa`` on ``[s, a]``, trunk ``Fs`` on ``[sa, z]``; output ``[n, batch, out_dim]``."""

    def __init__(self, obs_dim: int, action_dim: int, z_dim: int, out_dim: int, block: dict[str, Any]) -> None:
        super().__init__()
        self.num_parallel = block.get("num_parallel", 2)
        self.embed_z = embedding(self.num_parallel, obs_dim + z_dim, block)
        self.embed_sa = embedding(self.num_parallel, obs_dim + action_dim, block)
        self.Fs = head(self.num_parallel, out_dim, block)

    def forward(self, obs: torch.Tensor, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        if self.num_parallel > 1:
            obs, z, action = (x.expand(self.num_parallel, *x.shape) for x in (obs, z, action))
        z_embedding = self.embed_z(torch.cat([obs, z], dim=-1))
        sa_embedding = self.embed_sa(torch.cat([obs, action], dim=-1))
        out = self.Fs(torch.cat([sa_embedding, z_embedding], dim=-1))
        return out if self.num_parallel > 1 else out.unsqueeze(0)


class Actor(nn.Module):
    """The policy trunk: towers ``embed_z`` on ``[s, z]`` and ``embed_s`` on ``s``, head ``policy``
    on ``[s, z]`` then tanh (on normalised observations)."""

    def __init__(self, obs_dim: int, action_dim: int, z_dim: int, block: dict[str, Any]) -> None:
        super().__init__()
        self.embed_z = embedding(1, obs_dim + z_dim, block)
        self.embed_s = embedding(1, obs_dim, block)
        self.policy = head(1, action_dim, block)

    def forward(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        hidden = torch.cat([self.embed_s(obs), self.embed_z(torch.cat([obs, z], dim=-1))], dim=-1)
        return torch.tanh(self.policy(hidden))


class BackwardMap(nn.Module):
    """B(s): linear, layer norm, tanh, ``hidden_layers - 1`` ReLU layers, linear to z_dim, then the
    sqrt(d) sphere if ``norm``."""

    def __init__(self, obs_dim: int, z_dim: int, block: dict[str, Any]) -> None:
        super().__init__()
        hidden = block["hidden_dim"]
        modules: list[nn.Module] = [nn.Linear(obs_dim, hidden), nn.LayerNorm(hidden), nn.Tanh()]
        for _ in range(block.get("hidden_layers", 1) - 1):
            modules += [nn.Linear(hidden, hidden), nn.ReLU()]
        self.net = nn.Sequential(*modules, nn.Linear(hidden, z_dim))
        self.norm = bool(block.get("norm", True))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out = self.net(obs)
        return math.sqrt(out.shape[-1]) * F.normalize(out, dim=-1) if self.norm else out


class Discriminator(nn.Module):
    """FB-CPR's discriminator logits on ``[z, s]``: linear, layer norm, tanh, ``hidden_layers - 1``
    ReLU layers, linear to 1."""

    def __init__(self, obs_dim: int, z_dim: int, block: dict[str, Any]) -> None:
        super().__init__()
        hidden = block["hidden_dim"]
        modules: list[nn.Module] = [nn.Linear(z_dim + obs_dim, hidden), nn.LayerNorm(hidden), nn.Tanh()]
        for _ in range(block.get("hidden_layers", 1) - 1):
            modules += [nn.Linear(hidden, hidden), nn.ReLU()]
        self.trunk = nn.Sequential(*modules, nn.Linear(hidden, 1))

    def forward(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.trunk(torch.cat([z, obs], dim=-1))


class MetaMotivoPolicy(nn.Module):
    """pi(s, z) with its observation normaliser, as one module (what TD3(I) and ReLA-a copy and train).

    :param normalizer: the observation normaliser (:class:`ObservationNormalizer` or ``nn.Identity``).
    :param net: the policy network on normalised observations.
    """

    def __init__(self, normalizer: nn.Module, net: Actor) -> None:
        super().__init__()
        self.normalizer, self.net = normalizer, net

    @classmethod
    def build(
        cls, obs_dim: int, action_dim: int, z_dim: int, actor_block: dict[str, Any], norm_obs: bool = True
    ) -> MetaMotivoPolicy:
        """A fresh policy of the shapes of a config's ``archi.actor`` block (weights to be loaded)."""
        return cls(
            ObservationNormalizer(obs_dim) if norm_obs else nn.Identity(), Actor(obs_dim, action_dim, z_dim, actor_block)
        )

    def forward(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.net(self.normalizer(obs), z)
