"""The BFM interface: :class:`BaseBFM`, the frozen model every BFM (FB, HILP, PSM, Meta Motivo)
implements, and the checks shared by the models' config dataclasses. Its checkpoints are written
and read by :mod:`sb3_latent.bfm.checkpoint`.
"""

from __future__ import annotations

import abc
import dataclasses
import math
import os
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from sb3_latent.bfm.checkpoint import CHECKPOINT_FORMAT_VERSION, InferenceBuffer, load_bfm, save_bfm
from sb3_latent.bfm.nn import project_to_sphere
from sb3_latent.version import __version__

TensorLike = torch.Tensor | np.ndarray


def _config_value_error(name: str, value: float | int, default: object) -> str | None:
    """What is wrong with ``value`` for the BFM config field ``name`` (whose default is
    ``default``), or None if it lies in the field's domain."""
    if isinstance(default, bool):
        return None
    if isinstance(default, int):  # sizes and update counts
        low = 0 if name == "feature_steps" else 1
        return None if value >= low else f"expected an int >= {low}"
    if not math.isfinite(value):
        return "expected a finite number"
    if "discount" in name:
        return None if 0 < value < 1 else "expected a discount in (0, 1)"
    if name.startswith("lr_"):
        return None if value > 0 else "expected a learning rate > 0"
    if name.endswith("tau"):
        return None if 0 < value <= 1 else "expected a Polyak rate in (0, 1]"
    if name.endswith("prob") or name == "expectile":
        return None if 0 <= value <= 1 else "expected a value in [0, 1]"
    if name == "weight_ema":
        return None if 0 <= value < 1 else "expected a decay in [0, 1)"
    if name in ("actor_noise", "actor_noise_clip", "ortho_coef", "reward_ridge"):
        return None if value >= 0 else "expected a value >= 0"
    return None


def check_config_values(config: Any) -> None:
    """Raise a ``ValueError`` naming the first field of a BFM config dataclass outside its
    domain: sizes >= 1 (``feature_steps`` >= 0), every float finite, discounts in (0, 1),
    learning rates > 0, Polyak rates in (0, 1], probabilities and the expectile in [0, 1],
    ``weight_ema`` in [0, 1), noise scales and loss weights >= 0. The configs call it on
    construction, so that a bad ``--set`` value or an edited ``config.json`` stops before training."""
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        if not isinstance(value, (int, float)):
            continue  # a wrong type is reported where the config is read (load_bfm, --set)
        problem = _config_value_error(field.name, value, field.default)
        if problem is not None:
            raise ValueError(f"{type(config).__name__}.{field.name} is {value!r}: {problem}")


class BaseBFM(nn.Module, abc.ABC):
    """A frozen behavioral foundation model: inference only (training lives in its trainer).

    Inputs are batched torch tensors or numpy arrays (converted to float32 on the model's
    device); outputs are torch tensors. Keep the two vectors apart: ``reward_weights`` gives
    w_r at regression scale, for value estimates ``psi^T w_r``; ``infer_z`` gives the policy
    latent z_r = project(w_r) on the sqrt(d) sphere, for ``act`` and ``successor_features``.

    :param obs_dim: observation dimension.
    :param action_dim: action dimension.
    :param config: the model's config dataclass.
    :param domain: the task domain the model was trained on (checked against envs), if known.
    :param preset: name of the preset the config came from, for the record.

    ``lineage`` is the training record a checkpoint carries in ``config.json`` (``None`` if it has
    none): ``{"updates": cumulative gradient updates, "runs": [...]}``, one entry per training run
    that led to these weights (``updates_before``, ``updates_after``, ``commands``,
    ``data_command``, ``init_from``, ``wall_s``), oldest first.
    """

    kind: ClassVar[str]
    config_class: ClassVar[type]

    def __init__(self, obs_dim: int, action_dim: int, config: Any, domain: str | None = None, preset: str | None = None):
        super().__init__()
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.config = config
        self.domain = domain
        self.preset = preset
        self.inference_buffer: InferenceBuffer | None = None
        self.lineage: dict[str, Any] | None = None
        # A zero-size buffer that follows .to(): the device is read at every call that turns an
        # input into a tensor, and next(self.parameters()) walks the module tree each time.
        # Not persistent, so neither checkpoints nor state_dict see it.
        self.register_buffer("_device_anchor", torch.empty(0), persistent=False)

    @property
    def z_dim(self) -> int:
        return self.config.z_dim

    @property
    def device(self) -> torch.device:
        return self._device_anchor.device

    def _as_tensor(self, x: TensorLike) -> torch.Tensor:
        return torch.as_tensor(x, dtype=torch.float32, device=self.device)

    def _obs(self, obs: TensorLike, name: str = "obs") -> torch.Tensor:
        """A batch of observations as a tensor, ``[batch, obs_dim]``, or a clear error."""
        obs = self._as_tensor(obs)
        if obs.dim() != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"{name} has shape {tuple(obs.shape)}: expected [batch, {self.obs_dim}] (this model's obs_dim)")
        return obs

    def _action(self, action: TensorLike, batch: int) -> torch.Tensor:
        """The actions of a batch as a tensor, ``[batch, action_dim]``, or a clear error."""
        action = self._as_tensor(action)
        if action.shape != (batch, self.action_dim):
            raise ValueError(
                f"action has shape {tuple(action.shape)}: expected [{batch}, {self.action_dim}] (one per observation)"
            )
        return action

    def _z(self, z: TensorLike, batch: int) -> torch.Tensor:
        """Latents as a tensor: one ``[d]`` (or ``[1, d]``) for the whole batch, or ``[batch, d]``; else a clear error."""
        z = self._as_tensor(z)
        if z.dim() == 2 and len(z) == 1:  # [1, d] broadcasts over the batch like [d]
            z = z[0]
        if z.shape[-1:] != (self.z_dim,) or z.dim() > 2 or (z.dim() == 2 and len(z) != batch):
            raise ValueError(
                f"z has shape {tuple(z.shape)}: expected [{self.z_dim}] (one latent for the batch) or [{batch}, {self.z_dim}]"
            )
        return z

    def _rewards(self, reward: TensorLike, batch: int) -> torch.Tensor:
        """One reward per observation as a tensor ``[batch]``, or a clear error."""
        reward = self._as_tensor(reward)
        if reward.numel() != batch:
            raise ValueError(f"reward has {reward.numel()} entries for {batch} observations: expected one per observation")
        return reward.reshape(-1)

    def _obs_and_z(self, obs: TensorLike, z: TensorLike) -> tuple[torch.Tensor, torch.Tensor]:
        """Tensors of a batch of observations and their latents; one latent ``[d]`` is shared by the batch."""
        obs = self._obs(obs)
        z = self._z(z, len(obs))
        if z.dim() == 1:
            z = z.expand(obs.shape[0], -1)
        return obs, z

    # -- the interface -------------------------------------------------------------------
    @abc.abstractmethod
    def act(self, obs: TensorLike, z: TensorLike, deterministic: bool = True) -> torch.Tensor:
        """Action of pi_z at ``obs`` (in [-1, 1]); exploration noise when not deterministic."""

    @abc.abstractmethod
    def successor_features(self, obs: TensorLike, action: TensorLike, z: TensorLike) -> torch.Tensor:
        """psi(s, a, z) (F for FB), shape ``[batch, z_dim]``: ``psi^T w_r`` estimates Q^{pi_z}_r."""

    @abc.abstractmethod
    def features(self, obs: TensorLike) -> torch.Tensor:
        """phi(s), shape ``[batch, z_dim]``, with r(s) ~= phi(s)^T w_r."""

    @abc.abstractmethod
    def reward_weights(self, next_obs: TensorLike, reward: TensorLike) -> torch.Tensor:
        """w_r, the reward regressed on the features at their own scale, shape ``[z_dim]``."""

    def infer_z(self, next_obs: TensorLike, reward: TensorLike) -> torch.Tensor:
        """Zero-shot latent z_r = project(w_r) (paper Section 2)."""
        return self.project_z(self.reward_weights(next_obs, reward))

    def project_z(self, z: TensorLike) -> torch.Tensor:
        """Project onto the sphere of radius sqrt(d)."""
        return project_to_sphere(self._as_tensor(z))

    def sample_z(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` latents from the prior: Gaussian directions on the sqrt(d) sphere."""
        z = torch.randn(n, self.z_dim, generator=generator, device=self.device if generator is None else generator.device)
        return self.project_z(z)

    def q_value(self, obs: TensorLike, action: TensorLike, z: TensorLike, reward_weights: TensorLike) -> torch.Tensor:
        """``psi(s, a, z)^T w_r``, shape ``[batch]``: the model's estimate of Q^{pi_z}_r (uses w_r,
        never z_r). ``reward_weights`` is one ``[d]`` vector for the batch."""
        return self.successor_features(obs, action, z) @ self._reward_weights(reward_weights)

    def _reward_weights(self, reward_weights: TensorLike) -> torch.Tensor:
        w = self._as_tensor(reward_weights)
        if w.shape != (self.z_dim,):
            raise ValueError(
                f"reward_weights has shape {tuple(w.shape)}: expected one vector of shape ({self.z_dim},) for the batch"
            )
        return w

    def set_inference_buffer(self, buffer: InferenceBuffer) -> None:
        """Attach the states used for reward inference (kept in the checkpoint)."""
        for name, dim in (("observation", self.obs_dim), ("next_observation", self.obs_dim), ("action", self.action_dim)):
            array = getattr(buffer, name)
            if array.ndim != 2 or array.shape[1] != dim:
                raise ValueError(f"inference buffer field {name!r} has shape {array.shape}, expected [N, {dim}]")
        self.inference_buffer = buffer

    def check_domain(self, task_id: str, domain: str, source: str = "this model") -> None:
        """Raise a clear error if the model was trained on another domain than the task env
        ``task_id`` (of ``domain``); a model of unknown domain passes.

        :param source: what to name as the model in the message (e.g. its checkpoint path).
        """
        if self.domain is not None and self.domain != domain:
            raise ValueError(
                f"{source}: the BFM was trained on domain {self.domain!r}, but the task env {task_id} is {domain!r}"
            )

    def check_spaces(self, observation_space: Any, action_space: Any, source: str = "this model") -> None:
        """Raise a clear error if an env's observation or action space does not fit the model.

        :param source: what to name as the model in the message (e.g. its checkpoint path).
        """
        if observation_space.shape != (self.obs_dim,):
            raise ValueError(
                f"{source}: obs_dim is {self.obs_dim} but the env's observations have shape {observation_space.shape}"
            )
        if action_space.shape != (self.action_dim,):
            raise ValueError(
                f"{source}: action_dim is {self.action_dim} but the env's actions have shape {action_space.shape}"
            )

    # -- checkpoints ---------------------------------------------------------------------
    def config_dict(self) -> dict[str, Any]:
        """What the model's checkpoint records in ``config.json`` (saving adds the files' ``sha256``)."""
        return {
            "format_version": CHECKPOINT_FORMAT_VERSION,
            "package_version": __version__,
            "kind": self.kind,
            "preset": self.preset,
            "domain": self.domain,
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "z_dim": self.z_dim,
            "config": dataclasses.asdict(self.config),
            **({"lineage": self.lineage} if self.lineage is not None else {}),
        }

    def save(self, path: str | os.PathLike, extra_files: dict[str, dict[str, torch.Tensor]] | None = None) -> None:
        """Write the checkpoint folder atomically (:func:`~sb3_latent.bfm.checkpoint.save_bfm`): an
        existing checkpoint at ``path`` is only replaced once the new one is completely written.

        :param path: the checkpoint folder.
        :param extra_files: further safetensors files (name -> tensors) to store alongside,
            e.g. a trainer's state for resuming.
        """
        save_bfm(self, path, extra_files)

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | torch.device = "cpu") -> BaseBFM:
        """Load a checkpoint folder; called on a subclass, the checkpoint must be of that kind."""
        return load_bfm(path, device=device, expected_kind=None if cls is BaseBFM else cls.kind)
