"""Per-task reward statistics of reward-free datasets, next to a baseline explorer's.

Each dataset is relabelled with every task of its domain (:func:`sb3_latent.envs.relabel`) on a
uniform random subset of its transitions, and the table gives, per task, the mean reward, its
99th percentile and the share of transitions with reward >= 0.5, for the dataset and for the
baseline (by default the ``random`` explorer's dataset of the same domain, collected with the
same budget)::

    python benchmarks/dataset_quality.py --data data --explorer rnd --baseline random \\
        --domains walker cheetah quadruped --out benchmarks/results/dataset_quality.md

The folders are ``<data>/<exorl domain>/<explorer>/buffer`` as written by
``python -m sb3_latent.data.collect``.
"""

from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path

import numpy as np

from sb3_latent.cli import ArgumentParser, run_cli
from sb3_latent.data.exorl import buffer_dir, load_transitions
from sb3_latent.envs import TASKS, env_id, relabel

#: reward at or above which a transition counts as "rewarded" in the table
REWARDED = 0.5


def reward_stats(rewards: np.ndarray) -> tuple[float, float, float]:
    """The mean, the 99th percentile and the share of rewards >= :data:`REWARDED`.

    :param rewards: rewards of the transitions, shape ``[N]``
    :return: ``(mean, p99, share)``
    """
    if not np.all(np.isfinite(rewards)):
        raise ValueError(f"{int(np.sum(~np.isfinite(rewards)))} non-finite reward(s) among {len(rewards)}")
    return float(rewards.mean()), float(np.percentile(rewards, 99)), float(np.mean(rewards >= REWARDED))


def dataset_rewards(folder: Path, domain: str, rows: int, seed: int) -> tuple[dict[str, np.ndarray], int]:
    """Relabel a random subset of a dataset with each task of ``domain``.

    :param folder: the dataset's buffer folder
    :param domain: its domain
    :param rows: transitions to relabel (all if the dataset is smaller)
    :param seed: seed of the subset
    :return: the rewards per task, and the dataset's number of transitions
    """
    data = load_transitions(folder)
    size = len(data.action)
    picked = np.sort(np.random.default_rng(seed).choice(size, size=min(rows, size), replace=False))
    states, actions = data.next_physics[picked], data.action[picked]
    return {task: relabel(env_id(domain, task), states, actions) for task in TASKS[domain]}, size


def main(argv: list[str] | None = None) -> None:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=Path("data"), help="dataset root (default: data)")
    parser.add_argument("--explorer", default="rnd", help="dataset folder name of the data to rate (default: rnd)")
    parser.add_argument("--baseline", default="random", help="dataset folder name of the baseline (default: random)")
    parser.add_argument("--domains", nargs="+", default=["walker", "cheetah", "quadruped"], choices=sorted(TASKS))
    parser.add_argument("--rows", type=int, default=200_000, help="transitions relabelled per dataset (default 200,000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="markdown file to write the table to")
    args = parser.parse_args(argv)
    if args.rows < 1:
        parser.error(f"--rows must be at least 1, got {args.rows}")
    folders = {
        (domain, name): buffer_dir(args.data, domain, name)
        for domain in args.domains
        for name in (args.explorer, args.baseline)
    }
    missing = [str(folder) for folder in folders.values() if not folder.is_dir()]
    if missing:
        parser.error(f"no dataset folder {', '.join(missing)} (make it with python -m sb3_latent.data.collect)")

    lines = [
        f"| domain | task | {args.explorer} mean | {args.explorer} p99 | {args.explorer} share >= {REWARDED} "
        f"| {args.baseline} mean | {args.baseline} p99 | {args.baseline} share >= {REWARDED} | p99 above {args.baseline} |",
        "|---|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    sizes = []
    for domain in args.domains:
        start = time.perf_counter()
        rated, rated_size = dataset_rewards(folders[domain, args.explorer], domain, args.rows, args.seed)
        base, base_size = dataset_rewards(folders[domain, args.baseline], domain, args.rows, args.seed)
        sizes.append(f"{domain}: {rated_size:,} {args.explorer} / {base_size:,} {args.baseline} transitions")
        for task in TASKS[domain]:
            ours, theirs = reward_stats(rated[task]), reward_stats(base[task])
            lines.append(
                f"| {domain} | {task} | {ours[0]:.3f} | {ours[1]:.3f} | {ours[2]:.4f} "
                f"| {theirs[0]:.3f} | {theirs[1]:.3f} | {theirs[2]:.4f} | {'yes' if ours[1] > theirs[1] else 'no'} |"
            )
        print(f"{domain}: relabelled in {time.perf_counter() - start:.0f} s", flush=True)
    table = "\n".join(lines)
    print(table)
    if args.out is not None:
        command = "python " + " ".join(shlex.quote(arg) for arg in [Path(sys.argv[0]).as_posix(), *sys.argv[1:]])
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(
            f"# Reward-free datasets rated per task\n\n"
            f"Command ({time.strftime('%Y-%m-%d')}): `{command}`\n\n"
            f"Rewards of {args.rows:,} transitions drawn uniformly from each dataset (seed {args.seed}), relabelled "
            f"with each task's reward. Datasets: {'; '.join(sizes)}.\n\n{table}\n"
        )
        print(f"wrote {args.out}")


if __name__ == "__main__":
    run_cli(main)
