"""Meta Motivo models (FB and FB-CPR, Tirinzoni et al. 2025) as frozen BFMs: the model and its
folder layout (:mod:`~sb3_latent.bfm.metamotivo.model`, which registers the layout with
:func:`~sb3_latent.bfm.checkpoint.load_bfm`), its networks (:mod:`~sb3_latent.bfm.metamotivo.networks`),
its inference buffers (:mod:`~sb3_latent.bfm.metamotivo.inference_buffer`), the releases on the
Hugging Face Hub (:mod:`sb3_latent.bfm.hub`) and the command line that writes a model with its
buffer as one folder (:mod:`~sb3_latent.bfm.metamotivo.cli`, ``python -m sb3_latent.bfm.metamotivo``).
"""

from sb3_latent.bfm.hub import HUB_FILES, HUB_INFERENCE_BUFFER, download_metamotivo
from sb3_latent.bfm.metamotivo.cli import main
from sb3_latent.bfm.metamotivo.inference_buffer import load_inference_buffer
from sb3_latent.bfm.metamotivo.model import (
    DEFAULT_DISCOUNT,
    EMBEDDING_MODELS,
    INFERENCE_CHUNK,
    SOFTMAX_TEMPERATURE,
    MetaMotivoConfig,
    MetaMotivoModel,
    is_metamotivo_folder,
    load_metamotivo,
    random_metamotivo,
    s1_archi,
)
from sb3_latent.bfm.metamotivo.networks import (
    Actor,
    BackwardMap,
    Block,
    Discriminator,
    EnsembleLayerNorm,
    ForwardMap,
    MetaMotivoPolicy,
    ObservationNormalizer,
    ResidualBlock,
    embedding,
    head,
)

__all__ = [
    "DEFAULT_DISCOUNT",
    "EMBEDDING_MODELS",
    "HUB_FILES",
    "HUB_INFERENCE_BUFFER",
    "INFERENCE_CHUNK",
    "SOFTMAX_TEMPERATURE",
    "Actor",
    "BackwardMap",
    "Block",
    "Discriminator",
    "EnsembleLayerNorm",
    "ForwardMap",
    "MetaMotivoConfig",
    "MetaMotivoModel",
    "MetaMotivoPolicy",
    "ObservationNormalizer",
    "ResidualBlock",
    "download_metamotivo",
    "embedding",
    "head",
    "is_metamotivo_folder",
    "load_inference_buffer",
    "load_metamotivo",
    "main",
    "random_metamotivo",
    "s1_archi",
]
