"""Meta Motivo checkpoints (FB and FB-CPR, Tirinzoni et al. 2025) as a frozen BFM.

A Meta Motivo folder, as its own code saves it and as the Hugging Face releases
(``facebook/metamotivo-S-1`` ... ``-M-1``) hold it, is ``config.json`` (the model's config:
``obs_dim``, ``action_dim``, ``archi`` with ``z_dim``, ``norm_z`` and one block per network, then
``inference_batch_size``, ``seq_length``, ``actor_std``, ``norm_obs``) and ``model.safetensors`` (the
state dict: ``_backward_map``, ``_forward_map``, ``_actor``, ``_obs_normalizer``, and for FB-CPR
``_critic`` and ``_discriminator``). There is no "kind" field: a folder is recognised by ``archi``.
Anything else in the folder (a pickled ``optimizers.pth``) is never read.

This module registers the layout with :func:`~sb3_latent.bfm.checkpoint.load_bfm`; the networks
are in :mod:`~sb3_latent.bfm.metamotivo.networks`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from sb3_latent.bfm.base import BaseBFM, TensorLike
from sb3_latent.bfm.checkpoint import (
    BUFFER_FILE,
    CONFIG_FILE,
    WEIGHTS_FILE,
    CheckpointError,
    ForeignLayout,
    InferenceBuffer,
    read_safetensors,
    register_layout,
)
from sb3_latent.bfm.metamotivo.inference_buffer import load_inference_buffer
from sb3_latent.bfm.metamotivo.networks import (
    Actor,
    BackwardMap,
    Discriminator,
    ForwardMap,
    MetaMotivoPolicy,
    ObservationNormalizer,
)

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


register_layout(ForeignLayout(MetaMotivoModel.kind, "Meta Motivo", is_metamotivo_folder, load_metamotivo))
