"""Meta Motivo checkpoints (FB and FB-CPR, Tirinzoni et al. 2025) as a frozen BFM.

A Meta Motivo folder, as its own code saves it and as the Hugging Face releases
(``facebook/metamotivo-S-1`` ... ``-M-1``) hold it, is ``config.json`` (the model's config:
``obs_dim``, ``action_dim``, ``archi`` with ``z_dim``, ``norm_z`` and one block per network, then
``inference_batch_size``, ``seq_length``, ``actor_std``, ``norm_obs``) and ``model.safetensors`` (the
state dict: ``_backward_map``, ``_forward_map``, ``_actor``, ``_obs_normalizer``, and for FB-CPR
``_critic`` and ``_discriminator``). There is no "kind" field: a folder is recognised by ``archi``.
Anything else in the folder (a pickled ``optimizers.pth``) is never read.

The networks here are written from the layout of those files, not from Meta Motivo's code (CC
BY-NC; it is neither copied nor imported): every observation goes through the frozen normaliser before every network; F and
the critic are ensembles whose linear weights are stored ``[n, in, out]``; B ends on the sqrt(d)
sphere; the discriminator takes ``[z, obs]`` (z first).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import socket
import urllib.parse
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from sb3_latent.bfm.base import BaseBFM, TensorLike
from sb3_latent.bfm.checkpoint import (
    BUFFER_FILE,
    CONFIG_FILE,
    WEIGHTS_FILE,
    CheckpointError,
    InferenceBuffer,
    load_bfm,
    read_safetensors,
)
from sb3_latent.bfm.nn import EnsembleLinear
from sb3_latent.cli import ArgumentParser, run_cli

#: The Hub files of a release that are read; the pickled ones next to them never are.
HUB_FILES = (CONFIG_FILE, WEIGHTS_FILE)
#: Rows of B evaluated at once by reward inference (bounds the memory of a large buffer).
INFERENCE_CHUNK = 65536
#: Meta Motivo's softmax-weighted reward inference: weights softmax(r / 0.1) over the samples.
SOFTMAX_TEMPERATURE = 0.1
#: The discount FB-CPR was trained with on HumEnv (paper appendix); Meta Motivo's config has none.
DEFAULT_DISCOUNT = 0.98
EMBEDDING_MODELS = ("simple", "residual")


@dataclasses.dataclass
class MetaMotivoConfig:
    """A Meta Motivo ``config.json``, field for field, plus the discount sb3-latent needs.

    :param obs_dim: observation dimension.
    :param action_dim: action dimension.
    :param archi: the networks: ``z_dim``, ``norm_z``, ``f``, ``b``, ``actor`` and, for FB-CPR,
        ``critic`` and ``discriminator`` (each a dict of its widths and depths).
    :param inference_batch_size: rows per chunk of Meta Motivo's own reward inference (kept for the record).
    :param seq_length: window of tracking inference (:meth:`MetaMotivoModel.tracking_z`).
    :param actor_std: std of the Gaussian noise of ``act(deterministic=False)``.
    :param norm_obs: whether observations are normalised (by the frozen running statistics).
    :param device: the device named in the file (the model is loaded where ``load_bfm`` is told).
    :param discount: gamma of F (not in Meta Motivo's files: FB-CPR on HumEnv used 0.98).
    """

    obs_dim: int
    action_dim: int
    archi: dict[str, Any]
    inference_batch_size: int = 500_000
    seq_length: int = 8
    actor_std: float = 0.2
    norm_obs: bool = True
    device: str = "cpu"
    discount: float = DEFAULT_DISCOUNT

    @property
    def z_dim(self) -> int:
        return int(self.archi["z_dim"])

    @property
    def is_cpr(self) -> bool:
        """FB-CPR (critic and discriminator) rather than plain FB."""
        return "critic" in self.archi and "discriminator" in self.archi

    def to_json(self) -> dict[str, Any]:
        """The ``config.json`` of this model in Meta Motivo's layout (``discount`` is not part of it)."""
        data = dataclasses.asdict(self)
        data.pop("discount")
        order = ("obs_dim", "action_dim", "device", "archi", "inference_batch_size", "seq_length", "actor_std", "norm_obs")
        return {key: data[key] for key in order}

    @classmethod
    def from_json(cls, data: Any, source: str) -> MetaMotivoConfig:
        """Parse and check a Meta Motivo ``config.json`` (``source`` names it in errors)."""
        if not isinstance(data, dict):
            raise CheckpointError(f"{source}: expected a JSON object")
        for field in ("obs_dim", "action_dim", "archi"):
            if field not in data:
                raise CheckpointError(f"{source}: field {field!r} missing")
        for field in ("obs_dim", "action_dim"):
            if not isinstance(data[field], int) or isinstance(data[field], bool) or data[field] < 1:
                raise CheckpointError(f"{source}: field {field!r} is {data[field]!r}, expected a positive int")
        archi = data["archi"]
        if not isinstance(archi, dict):
            raise CheckpointError(f"{source}: field 'archi' is {archi!r}, expected an object")
        for field in ("z_dim", "f", "b", "actor"):
            if field not in archi:
                raise CheckpointError(f"{source}: field 'archi.{field}' missing")
        for name in ("f", "actor", "critic"):
            block = archi.get(name)
            if block is None:
                continue
            if block.get("model", "simple") not in EMBEDDING_MODELS:
                raise CheckpointError(
                    f"{source}: field 'archi.{name}.model' is {block.get('model')!r}, expected one of {EMBEDDING_MODELS}"
                )
            if block.get("ensemble_mode", "batch") != "batch":
                raise CheckpointError(
                    f"{source}: field 'archi.{name}.ensemble_mode' is {block['ensemble_mode']!r}: only 'batch' is supported"
                )
            if block.get("embedding_layers", 2) < 2:
                raise CheckpointError(
                    f"{source}: field 'archi.{name}.embedding_layers' is {block['embedding_layers']!r}, expected >= 2"
                )
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{key: value for key, value in data.items() if key in known})


# -- building blocks ---------------------------------------------------------------------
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


# -- the model ---------------------------------------------------------------------------
class MetaMotivoModel(BaseBFM):
    """A Meta Motivo FB or FB-CPR model, frozen, behind the shared BFM contract.

    - ``act``: pi(s, z) (tanh of the policy head; ``deterministic=False`` adds N(0, actor_std)
      noise, clamped to [-1 + 1e-6, 1 - 1e-6]); z is used as given (latents from
      :meth:`project_z` / :meth:`sample_z` are on the sphere).
    - ``successor_features``: the mean of F's heads; :meth:`forward_heads` gives every head.
    - ``reward_weights``: w_r = mean_i r_i B(s'_i), at regression scale (Meta Motivo's own
      inference sums without 1/N, which the projection discards: ``infer_z`` is the same latent).
    - ``features``: B whitened over the inference buffer, phi(s) = Cov(B)^-1 B(s) (identity
      while no buffer is attached), so that phi(s)^T w_r regresses r.

    The replay-cache parts of ReLA (``act_observation_part``, ``successor_latent_part``) are not
    offered: the networks' towers are not split into state and latent halves here.

    :param obs_dim: observation dimension.
    :param action_dim: action dimension.
    :param config: the parsed ``config.json``.
    :param domain: the task domain, if known (checked against envs).
    :param preset: unused (the record of where a config came from, as for the other models).
    """

    kind = "metamotivo"
    config_class = MetaMotivoConfig
    config: MetaMotivoConfig

    def __init__(
        self, obs_dim: int, action_dim: int, config: MetaMotivoConfig, domain: str | None = None, preset: str | None = None
    ):
        super().__init__(obs_dim, action_dim, config, domain=domain, preset=preset)
        archi, z_dim = config.archi, config.z_dim
        self._backward_map = BackwardMap(obs_dim, z_dim, archi["b"])
        self._forward_map = ForwardMap(obs_dim, action_dim, z_dim, z_dim, archi["f"])
        self._actor = Actor(obs_dim, action_dim, z_dim, archi["actor"])
        self._obs_normalizer: nn.Module = ObservationNormalizer(obs_dim) if config.norm_obs else nn.Identity()
        if config.is_cpr:
            self._critic = ForwardMap(obs_dim, action_dim, z_dim, 1, archi["critic"])
            self._discriminator = Discriminator(obs_dim, z_dim, archi["discriminator"])
        # The policy with its normaliser, sharing the modules above (not registered again).
        object.__setattr__(self, "_policy", MetaMotivoPolicy(self._obs_normalizer, self._actor))
        self.register_buffer("_features_cov_inv", torch.eye(z_dim), persistent=False)
        self._features_cov_ready = False

    @property
    def actor(self) -> MetaMotivoPolicy:  # type: ignore[override]
        """pi(s, z) on raw observations (normaliser included)."""
        return self._policy

    def actor_arch(self) -> dict[str, Any]:
        """What builds a :class:`MetaMotivoPolicy` of this model's shape (plain JSON values)."""
        return {"kind": self.kind, "actor": dict(self.config.archi["actor"]), "norm_obs": bool(self.config.norm_obs)}

    @property
    def successor_network(self) -> nn.Module:
        raise NotImplementedError(
            "MetaMotivoModel offers no successor_network: ReLA's replay-buffer cache of state-only parts is not available "
            "for Meta Motivo models (use successor_features / q_value)"
        )

    # -- inference -----------------------------------------------------------------------
    def normalize_obs(self, obs: TensorLike) -> torch.Tensor:
        """The normalised observations every network sees, ``[batch, obs_dim]``."""
        return self._obs_normalizer(self._obs(obs))

    def project_z(self, z: TensorLike) -> torch.Tensor:
        """Onto the sqrt(d) sphere if the model's ``archi.norm_z`` (the releases: yes), else unchanged."""
        z = self._as_tensor(z)
        return math.sqrt(z.shape[-1]) * F.normalize(z, dim=-1) if self.config.archi.get("norm_z", True) else z

    def act(self, obs: TensorLike, z: TensorLike, deterministic: bool = True) -> torch.Tensor:
        mean = self._policy(*self._obs_and_z(obs, z))
        if deterministic:
            return mean
        noise = torch.empty(mean.shape, device=mean.device).normal_() * self.config.actor_std
        return (mean + noise).clamp(-1.0 + 1e-6, 1.0 - 1e-6)

    def forward_heads(self, obs: TensorLike, action: TensorLike, z: TensorLike) -> torch.Tensor:
        """F of every head, ``[num_parallel, batch, z_dim]``."""
        obs, z = self._obs_and_z(obs, z)
        return self._forward_map(self._obs_normalizer(obs), z, self._action(action, len(obs)))

    def successor_features(self, obs: TensorLike, action: TensorLike, z: TensorLike) -> torch.Tensor:
        return self.forward_heads(obs, action, z).mean(0)

    def backward(self, obs: TensorLike) -> torch.Tensor:
        """B(s), ``[batch, z_dim]`` (on the sqrt(d) sphere in the releases)."""
        return self._backward_map(self.normalize_obs(obs))

    def _backward_chunks(self, next_obs: TensorLike) -> list[torch.Tensor]:
        next_obs = self._obs(next_obs, "next_obs")
        return [self._backward_map(self._obs_normalizer(chunk)) for chunk in next_obs.split(INFERENCE_CHUNK)]

    def features(self, obs: TensorLike) -> torch.Tensor:
        if not self._features_cov_ready and self.inference_buffer is not None:
            with torch.no_grad():
                backward = torch.cat(self._backward_chunks(self.inference_buffer.next_observation))
                self._features_cov_inv.copy_(torch.linalg.pinv(backward.T @ backward / len(backward), hermitian=True))
            self._features_cov_ready = True
        return self.backward(obs) @ self._features_cov_inv

    def set_inference_buffer(self, buffer: InferenceBuffer) -> None:
        super().set_inference_buffer(buffer)
        self._features_cov_ready = False

    def reward_weights(self, next_obs: TensorLike, reward: TensorLike) -> torch.Tensor:
        chunks = self._backward_chunks(next_obs)
        reward = self._rewards(reward, sum(len(chunk) for chunk in chunks))
        total = sum(r.reshape(-1, 1).mul(b).sum(0) for r, b in zip(reward.split(INFERENCE_CHUNK), chunks, strict=False))
        return total / len(reward)

    def infer_z(self, next_obs: TensorLike, reward: TensorLike, temperature: float | None = None) -> torch.Tensor:
        """Zero-shot latent of a reward: project(w_r); with ``temperature`` (Meta Motivo's
        evaluation uses :data:`SOFTMAX_TEMPERATURE`) the samples are weighted by
        softmax(r / temperature) first: project(sum_i softmax_i r_i B(s'_i))."""
        if temperature is None:
            return self.project_z(self.reward_weights(next_obs, reward))
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature!r}")
        chunks = self._backward_chunks(next_obs)
        reward = self._rewards(reward, sum(len(chunk) for chunk in chunks))
        weighted = reward * torch.softmax(reward / temperature, dim=0)
        return self.project_z(
            sum(w.reshape(-1, 1).mul(b).sum(0) for w, b in zip(weighted.split(INFERENCE_CHUNK), chunks, strict=False))
        )

    def goal_z(self, goal_obs: TensorLike) -> torch.Tensor:
        """One latent per goal observation: project(B(g)), ``[batch, z_dim]``."""
        return self.project_z(self.backward(goal_obs))

    def tracking_z(self, next_obs: TensorLike) -> torch.Tensor:
        """Latents to track a sequence of T observations: z_t = project(mean of B(s_t..s_{t+L-1})),
        the window ``L = seq_length`` cut at the sequence's end, ``[T, z_dim]``."""
        backward = self.backward(next_obs)
        window = self.config.seq_length
        sums = torch.cat([backward.new_zeros(1, backward.shape[1]), backward.cumsum(0)])
        ends = torch.clamp(torch.arange(len(backward), device=backward.device) + window, max=len(backward))
        starts = torch.arange(len(backward), device=backward.device)
        return self.project_z((sums[ends] - sums[starts]) / (ends - starts).unsqueeze(1))

    def q_value(self, obs: TensorLike, action: TensorLike, z: TensorLike, reward_weights: TensorLike) -> torch.Tensor:
        """``mean_k F_k(s, a, z)^T w_r``, shape ``[batch]``."""
        return self.successor_features(obs, action, z) @ self._reward_weights(reward_weights)

    def critic(self, obs: TensorLike, action: TensorLike, z: TensorLike) -> torch.Tensor:
        """FB-CPR's critic of every head, ``[num_parallel, batch, 1]``."""
        self._require_cpr("critic")
        obs, z = self._obs_and_z(obs, z)
        return self._critic(self._obs_normalizer(obs), z, self._action(action, len(obs)))

    def discriminator_logits(self, obs: TensorLike, z: TensorLike) -> torch.Tensor:
        """FB-CPR's discriminator logits, ``[batch, 1]``."""
        self._require_cpr("discriminator")
        obs, z = self._obs_and_z(obs, z)
        return self._discriminator(self._obs_normalizer(obs), z)

    def discriminator(self, obs: TensorLike, z: TensorLike) -> torch.Tensor:
        """The discriminator's probability that (s, z) is expert data, ``[batch, 1]``."""
        return torch.sigmoid(self.discriminator_logits(obs, z))

    def discriminator_reward(self, obs: TensorLike, z: TensorLike) -> torch.Tensor:
        """log p - log(1 - p) of the discriminator's p clamped to [1e-7, 1 - 1e-7], ``[batch, 1]``."""
        p = self.discriminator(obs, z).clamp(1e-7, 1 - 1e-7)
        return p.log() - (1 - p).log()

    def _require_cpr(self, name: str) -> None:
        if not self.config.is_cpr:
            raise AttributeError(f"this Meta Motivo model is plain FB: it has no {name} (FB-CPR models do)")

    # -- checkpoints ---------------------------------------------------------------------
    def config_dict(self) -> dict[str, Any]:
        """Meta Motivo's ``config.json`` layout, so that its own code can read the folder too."""
        return self.config.to_json()


def is_metamotivo_folder(path: str | os.PathLike) -> bool:
    """Whether ``path`` holds a Meta Motivo ``config.json`` (``archi``, and no sb3-latent ``kind``)."""
    config_path = Path(path) / CONFIG_FILE
    if not config_path.is_file():
        return False
    try:
        data = json.loads(config_path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and "archi" in data and "kind" not in data


def load_metamotivo(
    path: str | os.PathLike, device: str | torch.device = "cpu", discount: float = DEFAULT_DISCOUNT
) -> MetaMotivoModel:
    """Load a Meta Motivo folder (``config.json`` + ``model.safetensors``; an
    ``inference_buffer.safetensors`` saved by sb3-latent is attached too). Nothing is unpickled.

    :param discount: gamma of the model's F (not stored by Meta Motivo).
    """
    path = Path(path)
    config_path = path / CONFIG_FILE
    try:
        data = json.loads(config_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CheckpointError(f"{config_path}: unreadable ({error})") from error
    config = dataclasses.replace(MetaMotivoConfig.from_json(data, str(config_path)), discount=discount)
    try:
        model = MetaMotivoModel(config.obs_dim, config.action_dim, config)
    except (KeyError, TypeError, ValueError) as error:
        raise CheckpointError(f"{config_path}: field 'archi' does not describe a Meta Motivo model ({error!r})") from error
    weights = read_safetensors(path / WEIGHTS_FILE, torch_tensors=True)
    expected = model.state_dict()
    missing, unexpected = sorted(set(expected) - set(weights)), sorted(set(weights) - set(expected))
    if missing or unexpected:
        raise CheckpointError(
            f"{path / WEIGHTS_FILE}: tensors missing {missing[:5]}, unexpected {unexpected[:5]} (for {CONFIG_FILE}'s archi)"
        )
    for key, value in expected.items():
        if weights[key].shape != value.shape:
            raise CheckpointError(
                f"{path / WEIGHTS_FILE}: tensor {key!r} has shape {tuple(weights[key].shape)}, expected {tuple(value.shape)} "
                f"(from {CONFIG_FILE}: obs_dim={config.obs_dim}, action_dim={config.action_dim}, z_dim={config.z_dim})"
            )
        if weights[key].is_floating_point() and not torch.isfinite(weights[key]).all():
            raise CheckpointError(f"{path / WEIGHTS_FILE}: tensor {key!r} has non-finite values")
    model.load_state_dict(weights)
    if (path / BUFFER_FILE).exists():
        model.set_inference_buffer(load_inference_buffer(path / BUFFER_FILE))
    model.to(device)
    model.eval()
    model.requires_grad_(False)
    return model


def random_metamotivo(obs_dim: int, action_dim: int, archi: dict[str, Any], seed: int = 0, **config: Any) -> MetaMotivoModel:
    """A Meta Motivo model of the given shapes with random weights (and random normaliser
    statistics), for tests and speed measurements without the released weights.

    :param archi: the ``archi`` block of a config (e.g. :func:`s1_archi`).
    :param config: other fields of :class:`MetaMotivoConfig`.
    """
    torch.manual_seed(seed)
    model = MetaMotivoModel(obs_dim, action_dim, MetaMotivoConfig(obs_dim, action_dim, archi, **config))
    if model.config.norm_obs:
        with torch.no_grad():
            model._obs_normalizer.running_mean.normal_()
            model._obs_normalizer.running_var.uniform_(0.5, 2.0)
    return model.eval().requires_grad_(False)


def s1_archi(
    z_dim: int = 256, hidden_dim: int = 1024, backward_hidden_dim: int = 256, discriminator_hidden_dim: int = 1024
) -> dict[str, Any]:
    """The ``archi`` of the released S-1 ... S-5 models (FB-CPR, "simple" networks); smaller
    widths give a model of the same layout."""
    simple = {"hidden_dim": hidden_dim, "model": "simple", "hidden_layers": 2, "embedding_layers": 2}
    ensemble = {**simple, "num_parallel": 2, "ensemble_mode": "batch"}
    return {
        "z_dim": z_dim,
        "norm_z": True,
        "f": dict(ensemble),
        "b": {"hidden_dim": backward_hidden_dim, "hidden_layers": 1, "norm": True},
        "actor": dict(simple),
        "critic": dict(ensemble),
        "discriminator": {"hidden_dim": discriminator_hidden_dim, "hidden_layers": 3},
    }


# -- the Hub -----------------------------------------------------------------------------
def download_metamotivo(repo_id: str, cache_dir: str | os.PathLike | None = None) -> Path:
    """Fetch ``config.json`` and ``model.safetensors`` of a Hub release (only those: never the
    pickled files) with ``huggingface_hub`` and return the local folder. Files already in its
    cache are used without a connection; otherwise, offline (no route to the Hub, or
    ``HF_HUB_OFFLINE=1``) or without huggingface_hub, this fails at once, saying how to place the
    folder by hand."""
    manual = (
        f"download {' and '.join(HUB_FILES)} from https://huggingface.co/{repo_id} into one folder by hand and pass that "
        "folder instead (load_bfm(folder), or bfm=folder)"
    )
    try:
        from huggingface_hub import constants, hf_hub_download
    except ImportError as error:
        raise CheckpointError(
            f"{repo_id}: huggingface_hub is not installed (pip install huggingface_hub); or {manual}"
        ) from error
    try:
        files = [Path(hf_hub_download(repo_id, name, cache_dir=cache_dir, local_files_only=True)) for name in HUB_FILES]
    except Exception:  # not (all) in the cache: fetch them below
        if constants.HF_HUB_OFFLINE or not _reachable(constants.ENDPOINT):
            raise CheckpointError(
                f"{repo_id}: not in the Hugging Face cache and the Hub ({constants.ENDPOINT}) cannot be reached; {manual}"
            ) from None
        try:
            files = [Path(hf_hub_download(repo_id, name, cache_dir=cache_dir)) for name in HUB_FILES]
        except Exception as error:  # unknown repo, HTTP errors: huggingface_hub raises many types
            raise CheckpointError(
                f"{repo_id}: could not fetch {', '.join(HUB_FILES)} from the Hugging Face Hub ({error}); {manual}"
            ) from error
    folders = {file.parent for file in files}
    if len(folders) != 1:
        raise CheckpointError(f"{repo_id}: the Hub files landed in different folders {sorted(map(str, folders))}")
    return folders.pop()


def _reachable(endpoint: str, timeout: float = 3.0) -> bool:
    """Whether a TCP connection to the host of ``endpoint`` (an https URL) opens within ``timeout`` seconds."""
    url = urllib.parse.urlparse(endpoint)
    try:
        socket.create_connection((url.hostname, url.port or 443), timeout=timeout).close()
    except OSError:
        return False
    return True


# -- inference buffers -------------------------------------------------------------------
def load_inference_buffer(path: str | os.PathLike, size: int | None = None, seed: int = 0) -> InferenceBuffer:
    """Read an inference buffer: Meta Motivo's HDF5 format (``observation``, ``action``,
    ``next_observation``, ``next_qpos``, ``next_qvel``, flat or with the ``next_*`` arrays in a
    ``next`` group; needs h5py: ``pip install sb3-latent[humenv]``) or sb3-latent's
    ``inference_buffer.safetensors``. For HDF5 the relabelling state of a row is
    ``[next_qpos, next_qvel]`` (what :func:`~sb3_latent.envs.relabel` takes for HumEnv).

    :param size: read only this many rows, drawn at random (``None``: all).
    :param seed: seed of that draw.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no inference buffer file there")
    if path.suffix == ".safetensors":
        arrays = read_safetensors(path, torch_tensors=False)
        missing = [name for name in InferenceBuffer.field_names() if name not in arrays]
        if missing:
            raise CheckpointError(f"{path}: arrays missing {missing}")
        try:
            buffer = InferenceBuffer(**{name: arrays[name] for name in InferenceBuffer.field_names()})
        except ValueError as error:
            raise CheckpointError(f"{path}: {error}") from error
        return buffer if size is None else buffer.subsample(size, seed)
    if path.suffix not in (".hdf5", ".h5"):
        raise CheckpointError(f"{path}: expected a .hdf5 / .h5 (Meta Motivo) or .safetensors (sb3-latent) inference buffer")
    try:
        import h5py
    except ImportError as error:
        raise CheckpointError(f"{path}: reading HDF5 buffers needs h5py (pip install h5py)") from error
    with h5py.File(path, "r") as file:

        def dataset(name: str) -> Any:
            if name in file:
                return file[name]
            if name.startswith("next_") and "next" in file and name[len("next_") :] in file["next"]:
                return file["next"][name[len("next_") :]]
            raise CheckpointError(f"{path}: dataset {name!r} missing (keys: {sorted(file.keys())})")

        names = ("observation", "action", "next_observation", "next_qpos", "next_qvel")
        datasets = {name: dataset(name) for name in names}
        rows = {name: d.shape[0] for name, d in datasets.items()}
        if len(set(rows.values())) != 1:
            raise CheckpointError(f"{path}: datasets have different numbers of rows: {rows}")
        n = rows["observation"]
        index = (
            slice(None)
            if size is None or size >= n
            else np.sort(np.random.default_rng(seed).choice(n, size=size, replace=False))
        )
        arrays = {name: np.asarray(d[index]) for name, d in datasets.items()}
    next_physics = np.concatenate([arrays["next_qpos"], arrays["next_qvel"]], axis=1).astype(np.float64)
    return InferenceBuffer(
        observation=arrays["observation"].astype(np.float32),
        action=arrays["action"].astype(np.float32),
        next_observation=arrays["next_observation"].astype(np.float32),
        next_physics=next_physics,
    )


#: The inference buffer of the Hub releases (HDF5, 2.8 GB), relative to the repository.
HUB_INFERENCE_BUFFER = "data/buffer_inference_500000.hdf5"


def main(argv: list[str] | None = None) -> None:
    """``python -m sb3_latent.bfm.metamotivo SOURCE --out FOLDER``: write a Meta Motivo model
    with ``--buffer-size`` rows of its inference buffer as one folder, ready for
    ``bfm=FOLDER`` (the latent envs, LoLA, ReLA, the zoo)."""

    parser = ArgumentParser(description=main.__doc__.split("\n")[0].strip("`"))
    parser.add_argument("source", help="a Meta Motivo folder or a Hub id (e.g. facebook/metamotivo-S-1)")
    parser.add_argument(
        "--buffer", default=None, help=f"an inference buffer file (default: the Hub release's {HUB_INFERENCE_BUFFER})"
    )
    parser.add_argument(
        "--buffer-size", type=int, default=100_000, help="rows drawn from it (Meta Motivo's evaluation uses 100,000)"
    )
    parser.add_argument("--out", required=True, help="the folder to write")
    args = parser.parse_args(argv)
    from sb3_latent.bfm.pretrained import load_pretrained

    try:
        is_folder = Path(args.source).is_dir()
        model = load_bfm(args.source) if is_folder else load_pretrained(args.source)
        buffer = args.buffer
        if buffer is None:
            if is_folder:
                raise SystemExit(f"{args.source}: a folder has no default inference buffer: pass --buffer")
            from huggingface_hub import hf_hub_download

            buffer = hf_hub_download(args.source, HUB_INFERENCE_BUFFER)
        model.set_inference_buffer(load_inference_buffer(buffer, size=args.buffer_size))
        model.save(args.out)
    except CheckpointError as error:
        raise SystemExit(str(error)) from error
    print(f"wrote {args.out}: use it as bfm={args.out!r}")


if __name__ == "__main__":
    run_cli(main)
