from sb3_latent.baselines import TD3Z, ReLAa, TD3Init, TD3WarmStart, TD3WarmStartResidual, make_td3_z
from sb3_latent.envs import register_envs
from sb3_latent.latent_env import BFMLatentEnv
from sb3_latent.lola import LoLA
from sb3_latent.rela import ReLA
from sb3_latent.version import __version__

register_envs()  # the task envs and, by the registrar of sb3_latent.latent_env, the latent envs

__all__ = [
    "BFMLatentEnv",
    "LoLA",
    "ReLA",
    "ReLAa",
    "TD3Init",
    "TD3WarmStart",
    "TD3WarmStartResidual",
    "TD3Z",
    "__version__",
    "make_td3_z",
]
