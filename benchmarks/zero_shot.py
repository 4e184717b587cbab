"""Zero-shot quality of BFMs on their domains' tasks, next to random policies and published numbers.

    python benchmarks/zero_shot.py --model pointmass_maze_fb walker_fb cheetah_fb quadruped_fb --episodes 50 \
        --curve walker=benchmarks/results/pretraining/walker_fb/zero_shot.csv --out benchmarks/results/zero_shot.md

For each task of each model's domain: mean and std of the episode return of pi_{z_r}
(deterministic), of uniformly random actions, and of pi_z for a random z per episode (the
"no-I" start), and the published FB return of ``../shared/ANCHORS.md`` (Touati et al. 2023 for
the locomotion domains, Agarwal et al. 2024 for the maze: paper-size networks, 1M updates or more
on 5-10M RND transitions) as a reference. "above random" says whether the zero-shot mean exceeds
both random baselines' mean plus their std. ``--curve DOMAIN=CSV`` adds the learning curve
(zero-shot return vs updates) that the pretraining CLI logged, as a table and a PNG next to the
markdown file.
"""

from __future__ import annotations

import csv
import platform
import sys
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from sb3_latent.bfm import evaluate_latents, infer_task_z, load_bfm
from sb3_latent.bfm.pretrained import PRETRAINED_DIR
from sb3_latent.bfm.zero_shot import episode_returns
from sb3_latent.cli import ArgumentParser, run_cli
from sb3_latent.envs import TASKS, env_id

#: FB zero-shot returns published on ExoRL RND data (``../shared/ANCHORS.md``): Touati et al. 2023 (T),
#: App. H.2, for the locomotion domains; Agarwal et al. 2024 (P), Table 1, for the maze's reach tasks.
PUBLISHED_FB = {
    ("walker", "stand"): 890,
    ("walker", "walk"): 760,
    ("walker", "run"): 388,
    ("walker", "flip"): 578,
    ("cheetah", "run"): 247,
    ("cheetah", "run_backward"): 185,
    ("cheetah", "walk"): 827,
    ("cheetah", "walk_backward"): 793,
    ("quadruped", "stand"): 815,
    ("quadruped", "walk"): 528,
    ("quadruped", "run"): 429,
    ("quadruped", "jump"): 651,
    ("pointmass_maze", "reach_top_left"): 898,
    ("pointmass_maze", "reach_top_right"): 275,
    ("pointmass_maze", "reach_bottom_left"): 517,
    ("pointmass_maze", "reach_bottom_right"): 19,
}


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
        ax.plot(*zip(*points, strict=False), label=task, marker=".")
    ax.set_xlabel("pretraining updates")
    ax.set_ylabel(f"zero-shot return ({curve_csv.name})")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    return "\n".join(lines)


def parse_curves(items: list[str]) -> dict[str, Path]:
    """``["walker=path.csv", ...]`` -> ``{"walker": Path("path.csv")}``."""
    curves = {}
    for item in items:
        domain, sep, path = item.partition("=")
        if not sep or domain not in TASKS:
            raise SystemExit(f"--curve expects DOMAIN=CSV with DOMAIN in {sorted(TASKS)}, got {item!r}")
        if not Path(path).is_file():
            raise SystemExit(f"--curve {item}: no such file {path}")
        curves[domain] = Path(path)
    return curves


def evaluate_model(name: str, episodes: int, seed: int) -> tuple[str, list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]]:
    """The domain of model ``name`` and, per task, its zero-shot, random-latent and random-action returns."""
    path = PRETRAINED_DIR / name if (PRETRAINED_DIR / name).is_dir() else Path(name)
    bfm = load_bfm(path)
    rows = []
    for task in TASKS[bfm.domain]:
        task_id = env_id(bfm.domain, task)
        zero_shot = evaluate_latents(bfm, task_id, infer_task_z(bfm, task_id), episodes, seed=seed)
        generator = torch.Generator().manual_seed(seed)
        random_z = evaluate_latents(bfm, task_id, bfm.sample_z(episodes, generator=generator), episodes, seed=seed)
        random_actions = random_policy_returns(task_id, episodes, seed)
        rows.append((task, zero_shot, random_z, random_actions))
        print(
            f"{name} {task}: zero-shot {zero_shot.mean():.1f}, random z {random_z.mean():.1f}, "
            f"random actions {random_actions.mean():.1f}",
            flush=True,
        )
    return bfm.domain, rows


def above_random(zero_shot: np.ndarray, *baselines: np.ndarray) -> bool:
    """Whether the zero-shot mean exceeds every baseline's mean plus its std."""
    return all(zero_shot.mean() > baseline.mean() + baseline.std() for baseline in baselines)


def main(argv: list[str] | None = None) -> None:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", nargs="+", default=["pointmass_maze_fb"], help="shipped model names or checkpoint folders")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--curve", nargs="*", default=[], metavar="DOMAIN=CSV", help="zero_shot.csv of a pretraining run, per domain"
    )
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/zero_shot.md"))
    parser.add_argument("--jobs", type=int, default=1, help="models evaluated in parallel processes (default 1)")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.jobs < 1:
        raise SystemExit(f"--episodes and --jobs must be at least 1, got {args.episodes} and {args.jobs}")
    curves = parse_curves(args.curve)
    torch.set_num_threads(1)

    def cell(x: np.ndarray) -> str:
        return f"{x.mean():.1f} ± {x.std():.1f}"

    lines = [
        "# Zero-shot returns of the shipped models",
        "",
        f"Command: `python {' '.join(sys.argv)}`  ",
        f"Machine: {platform.machine()}, {torch.get_num_threads()} torch thread(s), torch {torch.__version__}. "
        f"Mean ± std over {args.episodes} episodes of 1000 steps (max return 1000), env seeds "
        f"{args.seed}..{args.seed + args.episodes - 1}. "
        "Published FB: paper-size networks trained for 1M+ updates on 5-10M RND transitions (`../shared/ANCHORS.md`), a "
        "reference, "
        "not a like-for-like comparison.",
        "",
        "| model | task | zero-shot pi_{z_r} | random z (no-I) | random actions | above random (mean > mean + std of both) "
        "| published FB | share of published |",
        "|---|---|---|---|---|---|---:|---:|",
    ]
    with ProcessPoolExecutor(max_workers=args.jobs, initializer=torch.set_num_threads, initargs=(1,)) as pool:
        results = list(pool.map(evaluate_model, args.model, [args.episodes] * len(args.model), [args.seed] * len(args.model)))
    for name, (domain, rows) in zip(args.model, results, strict=False):
        for task, zs, rz, ra in rows:
            published = PUBLISHED_FB.get((domain, task))
            share = "" if not published else f"{zs.mean() / published:.2f}"
            lines.append(
                f"| `{name}` | {task} | {cell(zs)} | {cell(rz)} | {cell(ra)} | "
                f"{'yes' if above_random(zs, rz, ra) else '**no**'} "
                f"| {'' if published is None else published} | {share} |"
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for domain, curve in curves.items():
        png = args.out.with_name(f"{args.out.stem}_curve_{domain}.png")
        lines += [
            "",
            f"## {domain}: learning curve ({curve}, 10 episodes per point)",
            "",
            f"![curve]({png.name})",
            "",
            curve_table(curve, png),
        ]
    args.out.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    run_cli(main)
