"""Zero-shot quality of a BFM on its domain's tasks, next to a random policy and random latents.

    python benchmarks/zero_shot.py --model pointmass_maze_fb --episodes 50 \\
        --curve runs/fb_pointmass_g0995/zero_shot.csv --out benchmarks/results/zero_shot.md

For each task: mean and std of the episode return of pi_{z_r} (deterministic), of uniformly
random actions, and of pi_z for a random z per episode (the "no-I" start). ``--curve`` adds
the learning curve (zero-shot return vs updates) that the pretraining CLI logged, as a table
and a PNG next to the markdown file.
"""

from __future__ import annotations

import csv
import platform
import sys
from collections import defaultdict
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from sb3_latent.bfm import evaluate_latents, infer_task_z, load_bfm
from sb3_latent.bfm.zero_shot import episode_returns
from sb3_latent.bfm.pretrained import PRETRAINED_DIR
from sb3_latent.cli import ArgumentParser, run_cli
from sb3_latent.envs import TASKS, env_id


def random_policy_returns(task_id: str, episodes: int, seed: int) -> np.ndarray:
    envs = gym.make_vec(task_id, num_envs=episodes)
    envs.action_space.seed(seed)
    try:
        return episode_returns(envs, lambda obs: envs.action_space.sample(), seed)
    finally:
        envs.close()


def curve_table(curve_csv: Path, png: Path) -> str:
    curves: dict[str, list[tuple[int, float]]] = defaultdict(list)
    with curve_csv.open() as f:
        for row in csv.DictReader(f):
            curves[row["task"]].append((int(row["updates"]), float(row["return_mean"])))
    steps = sorted({u for points in curves.values() for u, _ in points})
    lines = ["| updates | " + " | ".join(curves) + " |", "|---" * (len(curves) + 1) + "|"]
    for step in steps:
        values = [dict(points).get(step) for points in curves.values()]
        lines.append(f"| {step} | " + " | ".join("" if v is None else f"{v:.0f}" for v in values) + " |")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for task, points in curves.items():
        ax.plot(*zip(*points), label=task, marker=".")
    ax.set_xlabel("pretraining updates")
    ax.set_ylabel(f"zero-shot return ({curve_csv.name})")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="pointmass_maze_fb", help="a shipped model name or a checkpoint folder")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--curve", type=Path, default=None, help="zero_shot.csv of the pretraining run")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/zero_shot.md"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    path = PRETRAINED_DIR / args.model if (PRETRAINED_DIR / args.model).is_dir() else Path(args.model)
    bfm = load_bfm(path)
    rows = []
    for task in TASKS[bfm.domain]:
        task_id = env_id(bfm.domain, task)
        zero_shot = evaluate_latents(bfm, task_id, infer_task_z(bfm, task_id), args.episodes, seed=args.seed)
        generator = torch.Generator().manual_seed(args.seed)
        random_z = evaluate_latents(bfm, task_id, bfm.sample_z(args.episodes, generator=generator), args.episodes, seed=args.seed)
        random_actions = random_policy_returns(task_id, args.episodes, args.seed)
        rows.append((task, zero_shot, random_z, random_actions))
        print(f"{task}: zero-shot {zero_shot.mean():.1f}, random z {random_z.mean():.1f}, random actions {random_actions.mean():.1f}", flush=True)

    def cell(x: np.ndarray) -> str:
        return f"{x.mean():.1f} ± {x.std():.1f}"

    lines = [
        f"# Zero-shot returns of `{args.model}`",
        "",
        f"Command: `python {' '.join(sys.argv)}`  ",
        f"Machine: {platform.machine()}, {torch.get_num_threads()} torch thread(s), torch {torch.__version__}. "
        f"Mean ± std over {args.episodes} episodes of 1000 steps (max return 1000), env seeds {args.seed}..{args.seed + args.episodes - 1}.",
        "",
        "| task | zero-shot pi_{z_r} | random z (no-I) | random actions |",
        "|---|---|---|---|",
    ]
    lines += [f"| {task} | {cell(zs)} | {cell(rz)} | {cell(ra)} |" for task, zs, rz, ra in rows]
    if args.curve is not None:
        png = args.out.with_name(args.out.stem + "_curve.png")
        lines += ["", f"## Learning curve ({args.curve}, 10 episodes per point)", "", f"![curve]({png.name})", "", curve_table(args.curve, png)]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    run_cli(main)
