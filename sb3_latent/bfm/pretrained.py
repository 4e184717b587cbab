"""The models shipped inside the package (no download): ``sb3_latent/pretrained/<name>/``."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from sb3_latent.bfm.base import BaseBFM
from sb3_latent.bfm.checkpoint import BUFFER_FILE, WEIGHTS_FILE, CheckpointError, load_bfm, read_checkpoint_config
from sb3_latent.bfm.hub import download_metamotivo

PRETRAINED_DIR = Path(__file__).resolve().parent.parent / "pretrained"

#: The embedded default model of each domain.
DEFAULT_PRETRAINED = {
    "pointmass_maze": "pointmass_maze_fb",
    "walker": "walker_fb",
    "cheetah": "cheetah_fb",
    "quadruped": "quadruped_fb",
}


def pretrained_path(name: str) -> Path:
    """Folder of a shipped model; raises with the list of shipped names if unknown."""
    path = PRETRAINED_DIR / name
    if not (path / "config.json").is_file():
        shipped = (
            sorted(p.name for p in PRETRAINED_DIR.iterdir() if (p / "config.json").is_file())
            if PRETRAINED_DIR.is_dir()
            else []
        )
        raise ValueError(f"no shipped model {name!r} in {PRETRAINED_DIR}; shipped: {shipped}")
    return path


def load_pretrained(name: str = "pointmass_maze_fb", device: str | torch.device = "cpu") -> BaseBFM:
    """Load a shipped model by name, e.g. ``load_pretrained("pointmass_maze_fb")``, or a Meta
    Motivo release from the Hugging Face Hub by its repository id, e.g.
    ``load_pretrained("facebook/metamotivo-S-1")`` (only its ``config.json`` and
    ``model.safetensors`` are fetched, into huggingface_hub's cache:
    :func:`~sb3_latent.bfm.hub.download_metamotivo`)."""
    if "/" in name:
        return load_bfm(download_metamotivo(name), device=device)
    return load_bfm(pretrained_path(name), device=device)


def bfm_folder(source: str | os.PathLike) -> Path:
    """The checkpoint folder a BFM argument names: ``source`` itself if it exists, else the
    shipped model of that name (``"pointmass_maze_hilp"``). A path that is neither is returned
    as is, for :func:`~sb3_latent.bfm.load_bfm` to report."""
    path = Path(source)
    if not path.exists() and (PRETRAINED_DIR / path.name / "config.json").is_file() and path.name == str(source):
        return PRETRAINED_DIR / path.name
    return path


def default_pretrained_name(domain: str) -> str:
    """Name of the shipped model used by default for ``domain``'s tasks."""
    if domain == "humenv":
        raise ValueError(
            "no model is shipped for humenv: pass a Meta Motivo folder as bfm=..., or load one from the Hub with "
            'sb3_latent.bfm.load_pretrained("facebook/metamotivo-S-1")'
        )
    if domain not in DEFAULT_PRETRAINED:
        raise ValueError(
            f"no shipped model for domain {domain!r} (shipped: {DEFAULT_PRETRAINED}); pass a checkpoint path instead"
        )
    return DEFAULT_PRETRAINED[domain]


def resolve_bfm(bfm: BaseBFM | str | os.PathLike | None, domain: str | None = None) -> tuple[BaseBFM, str | None]:
    """The frozen model that a ``bfm`` argument names, and the source to record for reloading it.

    :param bfm: a model (returned as is, source ``None``), a checkpoint folder (source: its
        absolute path), a shipped model's name (source: the name), or ``None``: the default
        shipped model of ``domain`` (source: its name).
    :param domain: the task's domain, needed when ``bfm`` is ``None``.
    """
    if isinstance(bfm, BaseBFM):
        return bfm, None
    if isinstance(bfm, (str, os.PathLike)):
        folder = bfm_folder(bfm)
        # A shipped model (bfm_folder found it by name) is recorded by name, a folder by its
        # absolute path: a recorded source then works from any working directory.
        source = str(bfm) if folder != Path(bfm) else str(folder.resolve())
        return load_bfm(folder), source
    if bfm is None:
        if domain is None:
            raise ValueError("bfm=None needs the task's domain to pick the shipped model")
        name = default_pretrained_name(domain)
        return load_pretrained(name), name
    raise TypeError(f"bfm must be a BaseBFM, a checkpoint folder, a shipped model's name or None, got {type(bfm).__name__}")


def export_model(
    checkpoint: str | Path, out: str | Path, inference_buffer_size: int | None = None, overwrite: bool = False
) -> Path:
    """Copy a training checkpoint as a frozen model: the validated model and its inference
    buffer, without the trainer's state (targets, optimisers) that only resuming needs.

    :param checkpoint: a training checkpoint folder (``RUN/checkpoint``)
    :param out: the folder to write: a new or empty one, or an exported model to replace (with
        ``overwrite``; what it holds besides the model, such as a README, is kept). A folder that
        holds other files and no model (a run's folder, with its own ``config.json``) is refused.
    :param inference_buffer_size: keep only this many inference-buffer rows, drawn uniformly
        (seed 0), to make a smaller folder; the model's weights and its other buffers (e.g. FB's
        whitening, estimated on the checkpoint's full inference buffer) are kept as they are
    :param overwrite: replace the exported model that ``out`` holds
    :return: ``out``
    """
    if Path(out).resolve() == Path(checkpoint).resolve():
        raise ValueError(
            f"{out}: exporting a checkpoint onto itself would drop its trainer state (needed to resume); choose another folder"
        )
    if inference_buffer_size is not None and inference_buffer_size < 1:
        raise ValueError(f"inference_buffer_size must be at least 1, got {inference_buffer_size}")
    _check_export_folder(Path(out), overwrite)
    model = load_bfm(checkpoint)
    if inference_buffer_size is not None:
        if model.inference_buffer is None:
            raise ValueError(f"{checkpoint}: has no inference buffer to subsample")
        model.set_inference_buffer(model.inference_buffer.subsample(inference_buffer_size, seed=0))
    model.save(out)
    return Path(out)


def _check_export_folder(out: Path, overwrite: bool) -> None:
    """Refuse an ``out`` of :func:`export_model` that holds files but no model, or a model
    without ``overwrite``. A run's checkpoint (its trainer state) is left to
    :func:`~sb3_latent.bfm.checkpoint.save_bfm`, which refuses it naming that state."""
    if not out.is_dir() or not any(out.iterdir()):
        return
    try:
        read_checkpoint_config(out)
    except CheckpointError as error:
        raise ValueError(
            f"{out} holds files but no exported model ({error}): exporting there would replace them; "
            "choose a new or empty folder"
        ) from error
    run_state = any(file.name not in (WEIGHTS_FILE, BUFFER_FILE) for file in out.glob("*.safetensors"))
    if not overwrite and not run_state:
        raise ValueError(f"{out} holds an exported model: pass --overwrite (overwrite=True) to replace it")
