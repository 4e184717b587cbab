"""Collect a reward-free dataset in ExoRL layout.

Usage::

    python -m sb3_latent.data.collect --domain pointmass_maze --explorer hold --episodes 500 \\
        --out data/exorl [--start uniform] [--seed 0]

Episodes go to ``<out>/<exorl domain>/<name>/buffer/``; ``<name>`` is the explorer's name
(``<explorer>_uniform`` with ``--start uniform``, so the two never mix) unless ``--name`` is
given. A run is resumable: it counts the episodes already there and
collects only the missing ones, under new indices, never overwriting a file. A resumed
``rnd`` run starts a fresh agent (the agent is not saved), with a seed derived from
``--seed`` and the number of episodes already there.

``rnd`` on locomotion is fastest batched: ``--n-envs 16 --train-freq 1 --gradient-steps 1``
steps 16 copies together and takes one TD3 (and RND) update per 16 transitions.
"""

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv
from tqdm.auto import tqdm

import sb3_latent.envs
from sb3_latent.cli import ArgumentParser, int_at_least, run_cli
from sb3_latent.data.exorl import Episode, buffer_dir, episode_files, parse_episode_name, write_episode
from sb3_latent.data.explorers import EXPLORERS, EpisodeRecorder, RNDExplorerConfig, make_explorer

__all__ = ["CollectConfig", "CollectResult", "collect", "main"]


@dataclass
class CollectConfig:
    """
    What to collect and where.

    :param domain: one of ``sb3_latent.envs.TASKS`` (``pointmass_maze``, ``walker``, ``cheetah``, ``quadruped``)
    :param explorer: one of :data:`~sb3_latent.data.explorers.EXPLORERS`
    :param episodes: number of episodes the dataset should hold when done
    :param out: dataset root
    :param task: the task whose (untrusted) reward is stored; default: the domain's first task
    :param start: pointmass only: ``"uniform"`` spreads start positions over the whole maze
    :param seed: seed of the explorer and the env
    :param episode_length: steps per episode
    :param name: dataset directory name under the domain; default: the explorer's name,
        suffixed with ``_<start>`` when ``start`` is given
    :param n_envs: ``rnd`` only: copies of the env stepped together (an SB3 ``DummyVecEnv``),
        so that the agent acts on a batch and updates once per ``n_envs * train_freq`` transitions
    :param train_freq: ``rnd`` only: steps of the batch of copies between updates; default: the
        explorer's (:class:`~sb3_latent.data.explorers.RNDExplorerConfig`)
    :param gradient_steps: ``rnd`` only: gradient steps per update; default: the explorer's
    """

    domain: str
    explorer: str
    episodes: int
    out: Path
    task: str | None = None
    start: str | None = None
    seed: int = 0
    episode_length: int = 1000
    name: str | None = None
    n_envs: int = 1
    train_freq: int | None = None
    gradient_steps: int | None = None

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if self.domain not in sb3_latent.envs.TASKS:
            raise ValueError(f"Unknown domain {self.domain!r}; choose one of {sorted(sb3_latent.envs.TASKS)}")
        if self.task is not None and self.task not in sb3_latent.envs.TASKS[self.domain]:
            raise ValueError(
                f"Unknown task {self.task!r} for {self.domain}; choose one of {sb3_latent.envs.TASKS[self.domain]}"
            )
        if self.explorer not in EXPLORERS:
            raise ValueError(f"Unknown explorer {self.explorer!r}; choose one of {sorted(EXPLORERS)}")
        if self.start is not None and self.domain != "pointmass_maze":
            raise ValueError(f"start={self.start!r} is only for pointmass_maze, not {self.domain}")
        if self.episodes < 0 or self.episode_length < 1:
            raise ValueError(f"Need episodes >= 0 and episode_length >= 1, got {self.episodes}, {self.episode_length}")
        for key in ("n_envs", "train_freq", "gradient_steps"):
            value = getattr(self, key)
            if value is not None and value < 1:
                raise ValueError(f"{key} must be at least 1, got {value}")
        rnd_only = {
            "n_envs": self.n_envs != 1,
            "train_freq": self.train_freq is not None,
            "gradient_steps": self.gradient_steps is not None,
        }
        if self.explorer != "rnd" and any(rnd_only.values()):
            keys = [key for key, given in rnd_only.items() if given]
            raise ValueError(
                f"{', '.join(keys)}: only the rnd explorer takes these (it is the one that learns), not {self.explorer}"
            )

    @property
    def buffer_dir(self) -> Path:
        """The directory the episodes go to."""
        default_name = self.explorer if self.start is None else f"{self.explorer}_{self.start}"
        return buffer_dir(self.out, self.domain, self.name or default_name)


@dataclass
class CollectResult:
    """
    :param files: the episode files written by this run
    :param existing: the number of episodes that were already there
    :param wall_time: seconds spent collecting
    """

    files: list[Path]
    existing: int
    wall_time: float


def collect(config: CollectConfig, progress: bool = True) -> CollectResult:
    """
    Collect episodes until the dataset holds ``config.episodes`` of them.

    :param config: what to collect and where
    :param progress: show a tqdm progress bar
    :return: the files written, how many episodes were already there, and the wall time
    """
    directory = config.buffer_dir
    existing = episode_files(directory) if directory.exists() else []
    missing = config.episodes - len(existing)
    if missing <= 0:
        return CollectResult(files=[], existing=len(existing), wall_time=0.0)
    next_idx = max((parse_episode_name(path)[0] for path in existing), default=-1) + 1
    # A resumed run must not replay the randomness of the run before it.
    seed = int(np.random.SeedSequence([config.seed, len(existing)]).generate_state(1)[0])

    task = config.task or sb3_latent.envs.TASKS[config.domain][0]
    env_kwargs = {} if config.start is None else {"start": config.start}
    files: list[Path] = []
    bar = tqdm(
        total=config.episodes,
        initial=len(existing),
        unit="episode",
        desc=f"{config.domain}/{config.explorer}",
        disable=not progress,
    )

    def write(episode: Episode) -> None:
        if len(files) < missing:
            files.append(write_episode(directory, episode, idx=next_idx + len(files)))
            bar.update(1)

    def make_recorder() -> EpisodeRecorder:
        env = gym.make(sb3_latent.envs.env_id(config.domain, task), max_episode_steps=config.episode_length, **env_kwargs)
        return EpisodeRecorder(env, on_episode=write)

    kwargs = {}
    if config.explorer == "rnd":
        settings = {key: getattr(config, key) for key in ("train_freq", "gradient_steps") if getattr(config, key) is not None}
        kwargs["config"] = dataclasses.replace(RNDExplorerConfig(), **settings)
    if config.n_envs > 1:
        # Copies run side by side, so whole rounds of n_envs episodes are collected.
        env = DummyVecEnv([make_recorder] * config.n_envs)
        recorders = list(env.envs)
        total_steps = -(-missing // config.n_envs) * config.n_envs * config.episode_length
    else:
        env = make_recorder()
        recorders = [env]
        total_steps = missing * config.episode_length
    explorer = make_explorer(config.explorer, env, seed=seed, **kwargs)
    start_time = time.perf_counter()
    try:
        explorer.explore(total_steps)
    finally:
        bar.close()
        env.close()
    wall_time = time.perf_counter() - start_time
    if len(files) != missing:
        raise RuntimeError(
            f"The {config.explorer} explorer finished {len(files)} of {missing} episodes in "
            f"{total_steps} steps ({sum(r.dropped_steps for r in recorders)} steps dropped in cut-short episodes)"
        )
    return CollectResult(files=files, existing=len(existing), wall_time=wall_time)


def main(argv: Sequence[str] | None = None) -> CollectResult:
    """
    The command line entry point (see the module docstring).

    :param argv: command line arguments; default ``sys.argv[1:]``
    :return: the collection's result
    """
    parser = ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domain", required=True, choices=sorted(sb3_latent.envs.TASKS))
    parser.add_argument("--explorer", required=True, choices=sorted(EXPLORERS))
    parser.add_argument("--episodes", required=True, type=int_at_least(0), help="episodes the dataset should hold when done")
    parser.add_argument("--out", required=True, type=Path, help="dataset root")
    parser.add_argument("--task", default=None, help="task whose (untrusted) reward is stored; default: the domain's first")
    parser.add_argument(
        "--start", default=None, choices=["uniform"], help="pointmass_maze: start positions over the whole maze"
    )
    parser.add_argument("--seed", default=0, type=int)
    parser.add_argument("--episode-length", default=1000, type=int_at_least(1), help="steps per episode (default 1000)")
    parser.add_argument("--name", default=None, help="dataset directory name; default: the explorer's name (+ _uniform)")
    parser.add_argument("--n-envs", default=1, type=int_at_least(1), help="rnd: env copies stepped as one batch (default 1)")
    parser.add_argument(
        "--train-freq", default=None, type=int_at_least(1), help="rnd: batch steps between updates (explorer's default: 2)"
    )
    parser.add_argument(
        "--gradient-steps", type=int_at_least(1), default=None, help="rnd: gradient steps per update (default 1)"
    )
    parser.add_argument(
        "--threads", default=1, type=int_at_least(1), help="torch threads (rnd's small networks are fastest on 1)"
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    config = CollectConfig(
        domain=args.domain,
        explorer=args.explorer,
        episodes=args.episodes,
        out=args.out,
        task=args.task,
        start=args.start,
        seed=args.seed,
        episode_length=args.episode_length,
        name=args.name,
        n_envs=args.n_envs,
        train_freq=args.train_freq,
        gradient_steps=args.gradient_steps,
    )
    result = collect(config, progress=not args.no_progress)
    print(
        f"{config.buffer_dir}: {result.existing} episode(s) were there, wrote {len(result.files)} in {result.wall_time:.1f} s"
    )
    return result


if __name__ == "__main__":
    run_cli(main)
