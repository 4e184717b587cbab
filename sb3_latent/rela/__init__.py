"""ReLA: Residual Latent Adaptation (paper Section 3.1), a subclass of SB3's TD3."""

from sb3_latent.rela.policies import BFMActor, LatentActor, ResidualLatentPolicy, ZeroShotTD3Policy
from sb3_latent.rela.rela import BFMAdaptationMixin, ReLA, split_env

__all__ = [
    "BFMActor",
    "BFMAdaptationMixin",
    "LatentActor",
    "ReLA",
    "ResidualLatentPolicy",
    "ZeroShotTD3Policy",
    "split_env",
]
