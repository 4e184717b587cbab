"""Baselines of the paper (Table 1 / Table 5): TD3 (I), warm-start TD3 (WSRL), ReLA-a, TD3-z.

The repository README's section "Paper Table 5 → code" maps every row of Table 5 to algorithm + flags.
"""

from sb3_latent.baselines.policies import ZeroShotTD3Policy
from sb3_latent.baselines.td3 import (
    PAPER_WARM_START_STEPS,
    TD3Z,
    ReLAa,
    TD3Init,
    TD3WarmStart,
    TD3WarmStartResidual,
    make_td3_z,
)

__all__ = [
    "PAPER_WARM_START_STEPS",
    "ReLAa",
    "TD3Init",
    "TD3WarmStart",
    "TD3WarmStartResidual",
    "TD3Z",
    "ZeroShotTD3Policy",
    "make_td3_z",
]
