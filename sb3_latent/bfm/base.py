"""The BFM interface and the safe checkpoint format.

A checkpoint is a folder:

- ``config.json``: model kind, preset, obs/action dims, z_dim, domain, package and format
  versions, the model's config dataclass, and the SHA-256 of each ``.safetensors`` file of the
  folder (``sha256``; a file without one, as in checkpoints written before it was added, loads
  unverified, with a warning);
- ``model.safetensors``: the network weights;
- ``inference_buffer.safetensors``: states from the pretraining data (observations, the
  actions taken, next observations and next physics states), relabelled with a task reward
  to infer its zero-shot latent.

Nothing is ever unpickled. Every problem found while loading raises :class:`CheckpointError`
naming the file and the field; a file whose bytes changed since it was saved (damage inside
the weights that leaves the file readable) fails its SHA-256. A non-finite weight or
inference-buffer entry is neither saved nor loaded: the error names the tensor.
"""

from __future__ import annotations

import abc
import dataclasses
import glob
import hashlib
import json
import math
import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.numpy import load_file as load_numpy_file
from safetensors.numpy import save_file as save_numpy_file
from safetensors.torch import load_file as load_torch_file
from safetensors.torch import save_file as save_torch_file
from torch import nn

from sb3_latent.bfm.nn import project_to_sphere
from sb3_latent.version import __version__

#: Bumped whenever the checkpoint layout changes incompatibly.
CHECKPOINT_FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
BUFFER_FILE = "inference_buffer.safetensors"

TensorLike = torch.Tensor | np.ndarray


class CheckpointError(ValueError):
    """A checkpoint folder that cannot be loaded; the message names the file and field."""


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


def check_finite_tensors(tensors: dict[str, TensorLike], where: str) -> None:
    """Raise a :class:`CheckpointError` naming the first floating-point tensor of ``tensors``
    that holds a NaN or an infinity; ``where`` names the file in the message."""
    for key, value in tensors.items():
        if isinstance(value, torch.Tensor):
            finite = not value.is_floating_point() or bool(torch.isfinite(value).all())
        else:
            finite = value.dtype.kind != "f" or bool(np.isfinite(value).all())
        if not finite:
            raise CheckpointError(f"{where}: tensor {key!r} holds non-finite values (NaN or inf)")


@dataclasses.dataclass
class InferenceBuffer:
    """Reward-free transitions kept with a model to infer task latents (w_r is regressed on them; z_r = project(w_r)).

    Row ``i`` is the transition ``observation[i] --action[i]--> next_observation[i]`` whose
    resulting physics state is ``next_physics[i]``: relabelling ``(next_physics, action)`` with a
    task reward gives the reward of that transition.
    """

    observation: np.ndarray
    action: np.ndarray
    next_observation: np.ndarray
    next_physics: np.ndarray

    def __post_init__(self) -> None:
        rows = {name: len(getattr(self, name)) for name in self.field_names()}
        if len(set(rows.values())) != 1:
            raise ValueError(f"InferenceBuffer fields have different numbers of rows: {rows}")

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    def __len__(self) -> int:
        return len(self.observation)

    def subsample(self, size: int, seed: int = 0) -> InferenceBuffer:
        """A random subset of ``size`` rows (all rows if the buffer is smaller)."""
        if size >= len(self):
            return self
        rows = np.sort(np.random.default_rng(seed).choice(len(self), size=size, replace=False))
        return InferenceBuffer(**{name: getattr(self, name)[rows] for name in self.field_names()})


_MODEL_KINDS: dict[str, type[BaseBFM]] = {}


def register_bfm(cls: type[BaseBFM]) -> type[BaseBFM]:
    """Class decorator: make a BFM class loadable from checkpoints by its ``kind``."""
    _MODEL_KINDS[cls.kind] = cls
    return cls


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
        }

    def save(self, path: str | os.PathLike, extra_files: dict[str, dict[str, torch.Tensor]] | None = None) -> None:
        """Write the checkpoint folder atomically: an existing checkpoint at ``path`` is only
        replaced once the new one is completely written.

        :param extra_files: further safetensors files (name -> tensors) to store alongside,
            e.g. a trainer's state for resuming.
        """
        path = Path(path).resolve()  # "." has no name to build the temporary folder's from
        if path.exists() and not path.is_dir():
            raise CheckpointError(f"{path}: a file is there; a checkpoint is a folder")
        # Replacing a checkpoint replaces its own files; files this save would not write (a
        # training run's trainer state, which resuming needs) would be lost with it.
        written = {WEIGHTS_FILE, BUFFER_FILE, *(extra_files or {})}
        lost = sorted(f.name for f in path.glob("*.safetensors") if f.name not in written) if path.is_dir() else []
        if lost:
            raise CheckpointError(
                f"{path} holds {', '.join(lost)} (a training run's state, needed to resume it), which saving a model there "
                "would delete: save to another folder"
            )
        # A non-finite weight (a diverged run) never replaces a checkpoint: checked before anything is written.
        state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        extra = {name: {k: v.detach().cpu().contiguous() for k, v in t.items()} for name, t in (extra_files or {}).items()}
        buffer = None
        if self.inference_buffer is not None:
            fields = InferenceBuffer.field_names()
            buffer = {name: np.ascontiguousarray(getattr(self.inference_buffer, name)) for name in fields}
        for name, tensors in ((WEIGHTS_FILE, state), (BUFFER_FILE, buffer or {}), *extra.items()):
            check_finite_tensors(tensors, f"{path / name} (not saved; what {path} held is kept)")
        path.parent.mkdir(parents=True, exist_ok=True)
        recover_interrupted_save(path)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
        try:
            save_torch_file(state, str(tmp / WEIGHTS_FILE))
            if buffer is not None:
                save_numpy_file(buffer, str(tmp / BUFFER_FILE))
            for name, tensors in extra.items():
                save_torch_file(tensors, str(tmp / name))
            checksums = {file.name: file_sha256(file) for file in sorted(tmp.glob("*.safetensors"))}
            (tmp / CONFIG_FILE).write_text(json.dumps({**self.config_dict(), "sha256": checksums}, indent=2))
            _replace_dir(tmp, path)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | torch.device = "cpu") -> BaseBFM:
        """Load a checkpoint folder; called on a subclass, the checkpoint must be of that kind."""
        return load_bfm(path, device=device, expected_kind=None if cls is BaseBFM else cls.kind)


def _recorded_checksums(folder: Path) -> dict[str, str]:
    """The ``sha256`` map of a checkpoint folder's ``config.json`` (empty if it has none or
    cannot be read: :func:`read_checkpoint_config` reports that)."""
    try:
        checksums = json.loads((folder / CONFIG_FILE).read_text()).get("sha256", {})
    except (OSError, ValueError, AttributeError):
        return {}
    return checksums if isinstance(checksums, dict) else {}


def bfm_fingerprint(bfm: BaseBFM) -> str:
    """SHA-256 of the model's weights (its ``state_dict``): identifies the frozen BFM a saved
    adaptation run (ReLA, LoLA, the TD3 baselines) belongs to, without copying its weights."""
    digest = hashlib.sha256()
    for name, tensor in sorted(bfm.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def checked_fingerprint(bfm: BaseBFM, expected: str | None, source: str) -> str:
    """:func:`bfm_fingerprint` of ``bfm``, refusing it if a saved adaptation run recorded another
    one (``expected``; ``None`` accepts any): a latent or a critic means nothing on another
    model. ``source`` names the BFM in the error."""
    fingerprint = bfm_fingerprint(bfm)
    if expected is not None and fingerprint != expected:
        raise ValueError(
            f"the BFM (source {source}) is not the one this model was adapted on: "
            f"weights fingerprint {fingerprint[:12]}... != saved {expected[:12]}..."
        )
    return fingerprint


def _is_checkpoint_file(path: Path) -> bool:
    """The files a checkpoint consists of; any other file in its folder belongs to the user."""
    return path.name == CONFIG_FILE or path.suffix == ".safetensors"


def recover_interrupted_save(path: str | os.PathLike) -> None:
    """Clean up after a save of the checkpoint ``path`` that was killed: put back the previous
    checkpoint if the save was interrupted between moving it aside (as ``.<name>.old``) and
    moving the new one in (then ``.<name>.old`` is the only copy left), and delete the
    temporary folders (``.<name>.<random>``) of saves killed while writing."""
    path = Path(path)
    old = path.with_name(f".{path.name}.old")
    if old.is_dir() and not path.exists():
        old.rename(path)
    for orphan in path.parent.glob(f".{glob.escape(path.name)}.*"):
        if orphan != old and orphan.is_dir() and len(orphan.name) == len(path.name) + 10:  # mkdtemp's 8 random characters
            shutil.rmtree(orphan, ignore_errors=True)


def _replace_dir(new: Path, path: Path) -> None:
    """Move ``new`` to ``path``, keeping the old folder until the new one is in place (and
    putting it back if that fails). What the old folder holds besides checkpoint files (a
    README, notes) is copied into the new one: saving a model over a folder never deletes a
    user's files. Call :func:`recover_interrupted_save` before writing ``new``."""
    old = path.with_name(f".{path.name}.old")
    shutil.rmtree(old, ignore_errors=True)  # a stale copy: the checkpoint it backed up is in place
    if path.exists():
        for entry in path.iterdir():
            if _is_checkpoint_file(entry) or (new / entry.name).exists():
                continue
            if entry.is_dir():
                shutil.copytree(entry, new / entry.name, symlinks=True)
            else:
                shutil.copy2(entry, new / entry.name, follow_symlinks=False)
        path.rename(old)
    try:
        new.rename(path)
    except OSError:
        if old.exists():
            old.rename(path)
        raise
    shutil.rmtree(old, ignore_errors=True)


def read_checkpoint_config(path: str | os.PathLike) -> dict[str, Any]:
    """Read and validate ``config.json`` of a checkpoint folder."""
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"{path}: no checkpoint folder there")
    if not (path / WEIGHTS_FILE).exists() and (path / "checkpoint" / CONFIG_FILE).is_file():
        raise CheckpointError(f"{path}: a training run's folder, not a checkpoint: pass {path / 'checkpoint'}")
    config_path = path / CONFIG_FILE
    if not config_path.is_file():
        raise CheckpointError(f"{config_path}: file missing")
    try:
        config = json.loads(config_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise CheckpointError(f"{config_path}: not valid JSON ({error})") from error
    if not isinstance(config, dict):
        raise CheckpointError(f"{config_path}: expected a JSON object")
    for field in ("format_version", "package_version", "kind", "obs_dim", "action_dim", "z_dim", "config"):
        if field not in config:
            raise CheckpointError(f"{config_path}: field {field!r} missing")
    if config["format_version"] != CHECKPOINT_FORMAT_VERSION:
        raise CheckpointError(
            f"{config_path}: field 'format_version' is {config['format_version']!r}, but sb3-latent "
            f"{__version__} reads format {CHECKPOINT_FORMAT_VERSION} (written by package_version "
            f"{config['package_version']!r})"
        )
    for field, kind in (("kind", str), ("obs_dim", int), ("action_dim", int), ("z_dim", int), ("config", dict)):
        value = config[field]
        if not isinstance(value, kind) or isinstance(value, bool) or (kind is int and value < 1):
            raise CheckpointError(
                f"{config_path}: field {field!r} is {value!r}, expected a{' positive' if kind is int else ''} {kind.__name__}"
            )
    if config["kind"] not in _MODEL_KINDS:
        raise CheckpointError(f"{config_path}: field 'kind' is {config['kind']!r}, expected one of {sorted(_MODEL_KINDS)}")
    return config


def load_bfm(path: str | os.PathLike, device: str | torch.device = "cpu", expected_kind: str | None = None) -> BaseBFM:
    """Load any BFM checkpoint folder (see the module docstring), validating every file. A
    Meta Motivo folder (its ``config.json`` has ``archi`` and no ``kind``) is loaded by
    :func:`~sb3_latent.bfm.metamotivo.load_metamotivo`."""
    from sb3_latent.bfm.metamotivo import MetaMotivoModel, is_metamotivo_folder, load_metamotivo

    path = Path(path)
    if is_metamotivo_folder(path):
        if expected_kind not in (None, MetaMotivoModel.kind):
            raise CheckpointError(f"{path / CONFIG_FILE}: a Meta Motivo model, expected kind {expected_kind!r}")
        return load_metamotivo(path, device=device)
    config = read_checkpoint_config(path)
    if expected_kind is not None and config["kind"] != expected_kind:
        raise CheckpointError(f"{path / CONFIG_FILE}: field 'kind' is {config['kind']!r}, expected {expected_kind!r}")
    cls = _MODEL_KINDS[config["kind"]]
    try:
        model_config = cls.config_class(**config["config"])
    except (TypeError, ValueError) as error:
        raise CheckpointError(
            f"{path / CONFIG_FILE}: field 'config' does not fit {cls.config_class.__name__} ({error})"
        ) from error
    for field in dataclasses.fields(model_config):
        value, default = getattr(model_config, field.name), field.default
        expected = float if isinstance(default, float) else type(default)
        if isinstance(default, (bool, int, float, str)) and not (
            isinstance(value, expected) or (expected is float and type(value) is int)
        ):
            raise CheckpointError(
                f"{path / CONFIG_FILE}: field 'config.{field.name}' is {value!r}, expected a {expected.__name__}"
            )
    if model_config.z_dim != config["z_dim"]:
        raise CheckpointError(
            f"{path / CONFIG_FILE}: field 'z_dim' is {config['z_dim']} but config.z_dim is {model_config.z_dim}"
        )
    model = cls(
        config["obs_dim"], config["action_dim"], model_config, domain=config.get("domain"), preset=config.get("preset")
    )
    weights = read_safetensors(path / WEIGHTS_FILE, torch_tensors=True)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(weights))
    unexpected = sorted(set(weights) - set(expected))
    if missing or unexpected:
        raise CheckpointError(f"{path / WEIGHTS_FILE}: tensors missing {missing[:5]}, unexpected {unexpected[:5]}")
    for key, value in expected.items():
        if weights[key].shape != value.shape:
            raise CheckpointError(
                f"{path / WEIGHTS_FILE}: tensor {key!r} has shape {tuple(weights[key].shape)}, expected {tuple(value.shape)} "
                f"(from {CONFIG_FILE}: obs_dim={config['obs_dim']}, action_dim={config['action_dim']}, "
                f"z_dim={config['z_dim']})"
            )
    check_finite_tensors(weights, str(path / WEIGHTS_FILE))
    model.load_state_dict(weights)
    if BUFFER_FILE in config.get("sha256", {}) or (path / BUFFER_FILE).exists():
        arrays = read_safetensors(path / BUFFER_FILE, torch_tensors=False)
        missing = [name for name in InferenceBuffer.field_names() if name not in arrays]
        if missing:
            raise CheckpointError(f"{path / BUFFER_FILE}: arrays missing {missing}")
        check_finite_tensors(arrays, str(path / BUFFER_FILE))
        try:
            model.set_inference_buffer(InferenceBuffer(**{name: arrays[name] for name in InferenceBuffer.field_names()}))
        except ValueError as error:
            raise CheckpointError(f"{path / BUFFER_FILE}: {error}") from error
    model.to(device)
    model.eval()
    model.requires_grad_(False)
    return model


def file_sha256(file: Path) -> str:
    """The SHA-256 of a file's bytes, as hex."""
    digest = hashlib.sha256()
    with file.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_safetensors(file: Path, torch_tensors: bool) -> dict[str, Any]:
    """The tensors of a checkpoint's safetensors file (torch tensors, or numpy arrays). A
    missing, truncated or unreadable file, or one whose SHA-256 differs from the one its
    folder's ``config.json`` recorded, is a :class:`CheckpointError` naming it; a file with no
    recorded SHA-256 is read with a warning."""
    if not file.is_file():
        listed = " (config.json lists it)" if file.name in _recorded_checksums(file.parent) else ""
        raise CheckpointError(f"{file}: file missing{listed}")
    try:
        tensors = load_torch_file(str(file)) if torch_tensors else load_numpy_file(str(file))
    except (SafetensorError, OSError, ValueError) as error:
        raise CheckpointError(f"{file}: unreadable or truncated safetensors file ({error})") from error
    expected = _recorded_checksums(file.parent).get(file.name)
    if expected is None:
        warnings.warn(f"{file}: {CONFIG_FILE} records no SHA-256 for it (field 'sha256'): loaded unverified", stacklevel=2)
    elif file_sha256(file) != expected:
        raise CheckpointError(
            f"{file}: its bytes differ from the SHA-256 recorded in {CONFIG_FILE} (damaged or changed since it was saved)"
        )
    return tensors
