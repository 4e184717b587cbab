"""Inference buffers for Meta Motivo models: Meta Motivo's HDF5 files (the Hub releases' is
:data:`~sb3_latent.bfm.hub.HUB_INFERENCE_BUFFER`) and sb3-latent's ``inference_buffer.safetensors``."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from sb3_latent.bfm.checkpoint import CheckpointError, InferenceBuffer, read_inference_buffer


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
        buffer = read_inference_buffer(path)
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
