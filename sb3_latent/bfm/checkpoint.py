"""The safe checkpoint format of the BFMs: writing (:func:`save_bfm`), reading and validating
(:func:`load_bfm`), the registries of what it loads (the model kinds of sb3-latent's checkpoints,
:func:`register_bfm`, and the layouts of other packages' folders, :func:`register_layout`), and the
weights fingerprints of adaptation runs.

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

import dataclasses
import glob
import hashlib
import json
import os
import shutil
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.numpy import load_file as load_numpy_file
from safetensors.numpy import save_file as save_numpy_file
from safetensors.torch import load_file as load_torch_file
from safetensors.torch import save_file as save_torch_file

from sb3_latent.version import __version__

if TYPE_CHECKING:  # the interface imports this module: BaseBFM is named in annotations only
    from sb3_latent.bfm.base import BaseBFM

#: Bumped whenever the checkpoint layout changes incompatibly.
CHECKPOINT_FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
BUFFER_FILE = "inference_buffer.safetensors"


class CheckpointError(ValueError):
    """A checkpoint folder that cannot be loaded; the message names the file and field."""


def check_finite_tensors(tensors: dict[str, torch.Tensor | np.ndarray], where: str) -> None:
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


#: The model classes of sb3-latent's checkpoints, by the ``kind`` their ``config.json`` names (:func:`register_bfm`).
_MODEL_KINDS: dict[str, type[BaseBFM]] = {}


def register_bfm(cls: type[BaseBFM]) -> type[BaseBFM]:
    """Class decorator: make a BFM class loadable from checkpoints by its ``kind``."""
    _MODEL_KINDS[cls.kind] = cls
    return cls


@dataclasses.dataclass(frozen=True)
class ForeignLayout:
    """A model folder of another package's layout, which :func:`load_bfm` reads too (its
    ``config.json`` names no ``kind``, so the folder is recognised by its contents).

    :param kind: the ``kind`` of the models it holds (what ``load_bfm``'s ``expected_kind`` is compared with).
    :param name: what messages call such a model, e.g. ``"Meta Motivo"``.
    :param recognises: ``recognises(folder)``: whether a folder is of this layout.
    :param load: ``load(folder, device)``: the folder's model, validated, on ``device`` and frozen.
    """

    kind: str
    name: str
    recognises: Callable[[Path], bool]
    load: Callable[[Path, str | torch.device], BaseBFM]


#: The layouts of other packages' folders that :func:`load_bfm` reads, by model kind (:func:`register_layout`).
_FOREIGN_LAYOUTS: dict[str, ForeignLayout] = {}


def register_layout(layout: ForeignLayout) -> None:
    """Make :func:`load_bfm` read the folders of another package's layout (the module that
    defines the model registers it, as sb3-latent's own model classes register with :func:`register_bfm`)."""
    _FOREIGN_LAYOUTS[layout.kind] = layout


def save_bfm(bfm: BaseBFM, path: str | os.PathLike, extra_files: dict[str, dict[str, torch.Tensor]] | None = None) -> None:
    """Write the checkpoint folder of ``bfm`` atomically: an existing checkpoint at ``path`` is
    only replaced once the new one is completely written.

    :param bfm: the model to save (its :meth:`~sb3_latent.bfm.base.BaseBFM.config_dict`, weights
        and inference buffer).
    :param path: the checkpoint folder.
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
    if (path / CONFIG_FILE).is_file() and not _is_checkpoint_file(path / CONFIG_FILE):
        raise CheckpointError(
            f"{path / CONFIG_FILE} is not a checkpoint's (no field 'kind'), which saving a model there would replace: "
            "save to another folder"
        )
    # A non-finite weight (a diverged run) never replaces a checkpoint: checked before anything is written.
    state = {k: v.detach().cpu().contiguous() for k, v in bfm.state_dict().items()}
    extra = {name: {k: v.detach().cpu().contiguous() for k, v in t.items()} for name, t in (extra_files or {}).items()}
    buffer = None
    if bfm.inference_buffer is not None:
        fields = InferenceBuffer.field_names()
        buffer = {name: np.ascontiguousarray(getattr(bfm.inference_buffer, name)) for name in fields}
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
        (tmp / CONFIG_FILE).write_text(json.dumps({**bfm.config_dict(), "sha256": checksums}, indent=2))
        _replace_dir(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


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
    """The files a checkpoint consists of: its ``.safetensors`` files and a ``config.json`` that
    names a model ``kind``. Any other file in its folder (a README, a run's own ``config.json``)
    belongs to the user."""
    if path.name != CONFIG_FILE:
        return path.suffix == ".safetensors"
    try:
        config = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(config, dict) and "kind" in config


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
    if "lineage" in config:
        check_lineage(config["lineage"], str(config_path))
    return config


def check_lineage(lineage: Any, where: str) -> None:
    """Raise a :class:`CheckpointError` naming ``where`` unless ``lineage`` is a training record
    (:attr:`~sb3_latent.bfm.base.BaseBFM.lineage`): a cumulative update count and runs whose
    update counts follow each other up to it."""

    def count(value: Any) -> bool:
        return isinstance(value, int) and not isinstance(value, bool) and value >= 0

    if not isinstance(lineage, dict) or not count(lineage.get("updates")) or not isinstance(lineage.get("runs"), list):
        raise CheckpointError(f"{where}: field 'lineage' is {lineage!r}, expected {{'updates': int >= 0, 'runs': [...]}}")
    before = 0
    for index, run in enumerate(lineage["runs"]):
        if not isinstance(run, dict) or not count(run.get("updates_before")) or not count(run.get("updates_after")):
            raise CheckpointError(f"{where}: field 'lineage.runs[{index}]' lacks integer updates_before/updates_after")
        if not isinstance(run.get("commands"), list) or not all(isinstance(c, str) for c in run["commands"]):
            raise CheckpointError(f"{where}: field 'lineage.runs[{index}].commands' is not a list of strings")
        if not before <= run["updates_before"] <= run["updates_after"]:
            raise CheckpointError(
                f"{where}: field 'lineage.runs[{index}]' goes from {run['updates_before']} to {run['updates_after']} "
                f"updates after a run that ended at {before}"
            )
        before = run["updates_after"]
    if before != lineage["updates"]:
        raise CheckpointError(f"{where}: field 'lineage.updates' is {lineage['updates']}, but its last run ends at {before}")


def load_bfm(path: str | os.PathLike, device: str | torch.device = "cpu", expected_kind: str | None = None) -> BaseBFM:
    """Load any BFM checkpoint folder (see the module docstring), validating every file. A
    folder of a registered foreign layout (:func:`register_layout`; a Meta Motivo folder, whose
    ``config.json`` has ``archi`` and no ``kind``) is loaded by that layout's loader.

    :param expected_kind: refuse a model of another kind (``None``: any).
    """
    path = Path(path)
    layout = next((layout for layout in _FOREIGN_LAYOUTS.values() if layout.recognises(path)), None)
    if layout is not None:
        if expected_kind not in (None, layout.kind):
            raise CheckpointError(f"{path / CONFIG_FILE}: a {layout.name} model, expected kind {expected_kind!r}")
        return layout.load(path, device)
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
    model.lineage = config.get("lineage")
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
        buffer = read_inference_buffer(path / BUFFER_FILE)
        try:
            model.set_inference_buffer(buffer)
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


def read_inference_buffer(file: Path) -> InferenceBuffer:
    """The inference buffer of an ``inference_buffer.safetensors`` file, checked as
    :func:`read_safetensors` checks a file, then for every field's array, finite values and one
    row count; each problem is a :class:`CheckpointError` naming the file."""
    arrays = read_safetensors(file, torch_tensors=False)
    missing = [name for name in InferenceBuffer.field_names() if name not in arrays]
    if missing:
        raise CheckpointError(f"{file}: arrays missing {missing}")
    check_finite_tensors(arrays, str(file))
    try:
        return InferenceBuffer(**{name: arrays[name] for name in InferenceBuffer.field_names()})
    except ValueError as error:
        raise CheckpointError(f"{file}: {error}") from error
