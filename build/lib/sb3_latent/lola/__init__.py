"""LoLA: Lookahead Latent Adaptation, an on-policy search over a BFM's latents with RLOO gradients."""

from sb3_latent.lola.lola import LoLA, rloo_advantages, rloo_gradient
from sb3_latent.lola.policies import LatentGaussianPolicy

__all__ = ["LatentGaussianPolicy", "LoLA", "rloo_advantages", "rloo_gradient"]
