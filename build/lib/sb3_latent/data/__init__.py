"""Reward-free datasets: ExoRL-format read and write, explorers, collection and coverage.

The collector (:mod:`sb3_latent.data.collect`) and the pointmass coverage report
(:mod:`sb3_latent.data.coverage`) need :mod:`sb3_latent.envs`; import them by module.
"""

from sb3_latent.data.exorl import (
    DatasetError,
    DatasetNotFoundError,
    Episode,
    Transitions,
    buffer_dir,
    exorl_domain,
    load_transitions,
    read_episode,
    write_episode,
)
from sb3_latent.data.explorers import EXPLORERS, EpisodeRecorder, Explorer, make_explorer

__all__ = [
    "EXPLORERS",
    "DatasetError",
    "DatasetNotFoundError",
    "Episode",
    "EpisodeRecorder",
    "Explorer",
    "Transitions",
    "buffer_dir",
    "exorl_domain",
    "load_transitions",
    "make_explorer",
    "read_episode",
    "write_episode",
]
