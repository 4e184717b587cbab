"""Meta Motivo releases on the Hugging Face Hub (``facebook/metamotivo-S-1`` ... ``-M-1``): only
their ``config.json`` and ``model.safetensors`` are fetched, never the pickled files next to them."""

from __future__ import annotations

import os
import socket
import urllib.parse
from pathlib import Path

from sb3_latent.bfm.checkpoint import CONFIG_FILE, WEIGHTS_FILE, CheckpointError

#: The Hub files of a release that are read; the pickled ones next to them never are.
HUB_FILES = (CONFIG_FILE, WEIGHTS_FILE)
#: The inference buffer of the Hub releases (HDF5, 2.8 GB), relative to the repository.
HUB_INFERENCE_BUFFER = "data/buffer_inference_500000.hdf5"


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


def download_inference_buffer(repo_id: str) -> Path:
    """Fetch the inference buffer of a Hub release (:data:`HUB_INFERENCE_BUFFER`) into
    huggingface_hub's cache and return its path."""
    from huggingface_hub import hf_hub_download

    return Path(hf_hub_download(repo_id, HUB_INFERENCE_BUFFER))
