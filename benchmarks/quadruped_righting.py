"""Does a quadruped dataset, or a policy, ever turn the quadruped from its back onto its feet?

Every quadruped episode starts from a random orientation, so most episodes start on the back
or the side, and the four tasks pay mostly for being upright. This benchmark reads the torso's
upright value ``u`` (the z-component of its z-axis, 1 upright, -1 on its back) at every step from
the ``stand`` reward, which is ``(1 + u) / 2`` (``../shared/TASKS.md``), and prints, per source:
the share of steps with ``u > 0.9``, the share of episodes whose first step has ``u < 0``, the
share of those that reach ``u > 0.9`` later in the episode (a righting), and the share of steps
with ``u > 0.9`` in the other episodes (those that start up or on the side: does the source keep
the quadruped upright?).

Sources: reward-free datasets (relabelled with ``stand``), the zero-shot policies of a model
(``--tasks``; default ``stand``), and random actions (the same env seeds as the policies).

Usage: ``python benchmarks/quadruped_righting.py --data data/quadruped/rnd/buffer data/quadruped/random/buffer
--model quadruped_fb --tasks walk run stand jump --episodes 50 --out benchmarks/results/quadruped_righting.md``
"""

from __future__ import annotations

import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from sb3_latent.bfm import infer_task_z, load_bfm
from sb3_latent.bfm.pretrained import PRETRAINED_DIR
from sb3_latent.cli import ArgumentParser, run_cli
from sb3_latent.data.exorl import episode_files, read_episode
from sb3_latent.envs import TASKS, env_id
from sb3_latent.envs.relabel import relabel

STAND = env_id("quadruped", "stand")
UPRIGHT = 0.9


def upright_from_stand_reward(reward: np.ndarray) -> np.ndarray:
    """The torso's upright value ``u`` from the ``stand`` reward ``(1 + u) / 2``."""
    return 2.0 * np.asarray(reward) - 1.0


def righting_stats(upright: list[np.ndarray]) -> dict[str, float]:
    """Upright share, share of episodes starting upside down (``u < 0``), share of those righted, and
    upright share of the steps of the other episodes (NaN if every episode starts down).

    :param upright: one array of per-step upright values per episode
    """
    starts_down = np.array([u[0] < 0 for u in upright])
    righted = np.array([u[0] < 0 and bool((u[1:] > UPRIGHT).any()) for u in upright])
    starts_up = [u for u, down in zip(upright, starts_down, strict=True) if not down]
    return {
        "episodes": len(upright),
        "upright_share": float(np.mean(np.concatenate(upright) > UPRIGHT)),
        "starts_down": float(starts_down.mean()),
        "righted": float(righted.sum() / max(starts_down.sum(), 1)),
        "kept_upright": float(np.mean(np.concatenate(starts_up) > UPRIGHT)) if starts_up else float("nan"),
    }


def dataset_upright(directory: Path, max_episodes: int | None) -> list[np.ndarray]:
    """Per-episode upright values of the stored states of a buffer directory (``max_episodes`` of its
    episodes evenly spaced in index order; default: all)."""
    files = episode_files(directory)
    if max_episodes is not None and max_episodes < len(files):
        files = [files[i] for i in np.linspace(0, len(files) - 1, max_episodes).round().astype(int)]
    upright = []
    for path in files:
        episode = read_episode(path)
        upright.append(upright_from_stand_reward(relabel(STAND, episode.physics[1:], episode.action[1:])))
    return upright


@torch.no_grad()
def rollout_upright(policy, episodes: int, seed: int) -> list[np.ndarray]:
    """Per-episode upright values along ``episodes`` full ``stand`` episodes of ``policy`` (a batch of
    observations -> a batch of actions), env copy ``i`` from ``reset(seed=seed)``'s state ``i``."""
    envs = gym.make_vec(STAND, num_envs=episodes)
    try:
        obs, _ = envs.reset(seed=seed)
        envs.action_space.seed(seed)
        rewards, done = [], np.zeros(episodes, dtype=bool)
        while not done.all():
            obs, reward, terminated, truncated, _ = envs.step(policy(obs, envs))
            rewards.append(reward)
            done |= terminated | truncated
    finally:
        envs.close()
    return list(upright_from_stand_reward(np.stack(rewards, axis=1)))


def main(argv: list[str] | None = None) -> None:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", nargs="*", default=[], help="quadruped buffer directories")
    parser.add_argument("--max-episodes", type=int, default=None, help="episodes of each dataset, evenly spaced; default: all")
    parser.add_argument("--model", default=None, help="shipped model name or folder (its zero-shot policies)")
    parser.add_argument("--tasks", nargs="+", default=["stand"], choices=TASKS["quadruped"], help="the tasks of its policies")
    parser.add_argument("--episodes", type=int, default=50, help="policy episodes (env seeds seed..seed+n-1)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="markdown file to write")
    args = parser.parse_args(argv)

    sources: list[tuple[str, list[np.ndarray]]] = []
    for directory in args.data:
        sources.append((f"dataset `{directory}`", dataset_upright(Path(directory), args.max_episodes)))
    if args.model is not None:
        path = PRETRAINED_DIR / args.model if (PRETRAINED_DIR / args.model).is_dir() else Path(args.model)
        bfm = load_bfm(path)
        bfm.check_domain(STAND, "quadruped")
        for task in args.tasks:
            z = bfm.project_z(infer_task_z(bfm, env_id("quadruped", task))).reshape(1, -1)

            def policy(obs: np.ndarray, envs: gym.vector.VectorEnv, z: torch.Tensor = z) -> np.ndarray:
                return bfm.act(obs, z.expand(len(obs), -1), deterministic=True).cpu().numpy()

            sources.append((f"zero-shot {task} policy of `{args.model}`", rollout_upright(policy, args.episodes, args.seed)))
    if args.model is not None or not args.data:
        sources.append(
            ("random actions", rollout_upright(lambda obs, envs: envs.action_space.sample(), args.episodes, args.seed))
        )

    lines = [
        "# Quadruped: upright steps and rightings",
        "",
        f"Command: `python benchmarks/quadruped_righting.py {' '.join(sys.argv[1:] if argv is None else argv)}`",
        "",
        f"Upright: the torso's z-axis z-component above {UPRIGHT}. Starts down: the episode's first step has it below 0. "
        "Righted: of those, the share that is upright at a later step. Kept upright: the share of upright steps in the "
        "episodes that do not start down.",
        "",
        "| source | episodes | upright steps | starts down | righted | kept upright |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, upright in sources:
        s = righting_stats(upright)
        lines.append(
            f"| {name} | {s['episodes']} | {s['upright_share']:.3f} | {s['starts_down']:.2f} | {s['righted']:.3f} "
            f"| {s['kept_upright']:.3f} |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)


if __name__ == "__main__":
    run_cli(main)
