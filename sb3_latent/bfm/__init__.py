"""Behavioral foundation models: the shared interface, FB, HILP, PSM, Meta Motivo, checkpoints."""

from sb3_latent.bfm.base import BaseBFM
from sb3_latent.bfm.buffer import OfflineReplay, TransitionBatch
from sb3_latent.bfm.checkpoint import CheckpointError, InferenceBuffer, bfm_fingerprint, load_bfm
from sb3_latent.bfm.fb import FBConfig, FBModel, FBTrainer
from sb3_latent.bfm.hilp import HILPConfig, HILPModel, HILPTrainer
from sb3_latent.bfm.metamotivo import MetaMotivoModel
from sb3_latent.bfm.pretrained import load_pretrained
from sb3_latent.bfm.psm import PSMConfig, PSMModel, PSMTrainer
from sb3_latent.bfm.zero_shot import evaluate_latents, infer_task_z, task_reward_weights

__all__ = [
    "BaseBFM",
    "CheckpointError",
    "FBConfig",
    "FBModel",
    "FBTrainer",
    "HILPConfig",
    "HILPModel",
    "HILPTrainer",
    "InferenceBuffer",
    "MetaMotivoModel",
    "OfflineReplay",
    "PSMConfig",
    "PSMModel",
    "PSMTrainer",
    "TransitionBatch",
    "bfm_fingerprint",
    "evaluate_latents",
    "infer_task_z",
    "load_bfm",
    "load_pretrained",
    "task_reward_weights",
]
