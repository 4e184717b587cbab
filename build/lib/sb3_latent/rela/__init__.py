"""ReLA: Residual Latent Adaptation (paper Section 3.1), a subclass of SB3's TD3."""

from sb3_latent.rela.policies import LatentActor, ResidualLatentPolicy
from sb3_latent.rela.rela import ReLA

__all__ = ["LatentActor", "ReLA", "ResidualLatentPolicy"]
