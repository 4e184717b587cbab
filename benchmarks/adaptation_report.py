"""Reports of the adaptation grid (``benchmarks/adaptation.py``): the per-grid report written
after each grid command, and a summary of several grids by domain and over all their tasks.

    python benchmarks/adaptation_report.py benchmarks/results/adaptation_cpu benchmarks/results/adaptation_dmc/walker \\
        --out benchmarks/results/adaptation_dmc/summary.md

The summary takes each run's last evaluation (its budget), and gives per domain (and BFM) and
over all the grids' tasks: the budgets, the runs, the mean zero-shot and adapted returns and the
rliable IQM of the improvement over zero-shot with its 95% bootstrap interval, and how many runs
fell below zero-shot's spread at some evaluation; one plot panel per domain shows the improvement
curves. ``--budget N`` summarises every run at N episodes (runs of different lengths side by side)
and ``--algos`` keeps some algorithm labels only. Text below :data:`HAND_WRITTEN_MARKER` survives a
rewrite.
"""

from __future__ import annotations

import argparse
import csv
import platform
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

from sb3_latent.cli import ArgumentParser, run_cli

#: The columns of a grid's ``runs.csv``, one row per evaluation of a run.
FIELDS = [
    "bfm",
    "task",
    "algo",
    "seed",
    "episodes",
    "env_steps",
    "return_mean",
    "return_std",
    "zero_shot",
    "improvement_pct",
    "cos_sim_zr",
    "wall_s",
]
#: Fewer runs than this get the IQM alone in the summary: a bootstrap over one or two runs is no interval.
MIN_RUNS_FOR_INTERVAL = 3


def read_rows(csv_path: Path) -> list[dict[str, Any]]:
    with csv_path.open() as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        for key in ("seed", "episodes", "env_steps"):
            row[key] = int(row[key])
        for key in ("return_mean", "return_std", "zero_shot", "improvement_pct", "cos_sim_zr", "wall_s"):
            row[key] = float(row[key])
    return rows


def iqm_interval(values: np.ndarray, reps: int = 2000) -> tuple[float, float, float]:
    """rliable's IQM of ``values`` (one per run) and its 95% bootstrap interval over the runs:
    ``(iqm, low, high)``. The same values always give the same interval."""
    from rliable import library as rly
    from rliable import metrics

    # rliable 1.2 hands its random_state to arch 7, which ignores it and draws from NumPy's
    # global generator: seed that one.
    np.random.seed(0)
    point, interval = rly.get_interval_estimates(
        {"x": np.asarray(values, dtype=float).reshape(-1, 1)}, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=reps
    )
    return float(point["x"][0]), float(interval["x"][0, 0]), float(interval["x"][1, 0])


def aggregate(
    rows: list[dict[str, Any]], key: str = "improvement_pct", reps: int = 2000
) -> dict[str, dict[int, tuple[float, float, float]]]:
    """:func:`iqm_interval` of ``key`` over tasks x seeds (the runs pooled, not stratified by task), per
    algorithm and evaluation point: ``{algo: {episodes: (iqm, low, high)}}``. Runs whose
    value is NaN (zero-shot near 0, or no latent) are left out."""
    out: dict[str, dict[int, tuple[float, float, float]]] = {}
    for algo in sorted({r["algo"] for r in rows}):
        out[algo] = {}
        for episodes in sorted({r["episodes"] for r in rows if r["algo"] == algo}):
            values = np.array([r[key] for r in rows if r["algo"] == algo and r["episodes"] == episodes])
            values = values[np.isfinite(values)]
            if len(values):
                out[algo][episodes] = iqm_interval(values, reps)
    return out


def draw_curves(ax, stats: dict[str, dict[int, tuple[float, float, float]]], ylabel: str) -> None:
    """One line per algorithm of ``stats`` (IQM against episodes) with its interval as a band."""
    for algo, points in stats.items():
        if not points:
            continue
        x = np.array(sorted(points))
        iqm, low, high = (np.array([points[e][i] for e in x]) for i in range(3))
        ax.plot(x, iqm, label=algo, marker=".")
        ax.fill_between(x, low, high, alpha=0.2)
    ax.axhline(0.0 if "improvement" in ylabel else 1.0, color="gray", lw=0.8, ls="--")
    ax.set_xlabel("episodes of adaptation")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def plot_curves(stats: dict[str, dict[int, tuple[float, float, float]]], ylabel: str, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    draw_curves(ax, stats, ylabel)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)


def plot_maze_trajectories(csv_path: Path, algo: str, seed: int = 0) -> Path | None:
    """Paper Figure 3 in 2-D: per pointmass task, one episode of the zero-shot policy and of
    ``algo``'s adapted latent (run ``seed``), from the same start, drawn over the maze."""
    store = csv_path.with_name("latents.npz")
    if not store.exists():
        return None
    import gymnasium as gym
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from sb3_latent.bfm import infer_task_z, load_bfm
    from sb3_latent.bfm.pretrained import bfm_folder
    from sb3_latent.data.coverage import draw_maze
    from sb3_latent.envs import parse_env_id

    latents = np.load(store)
    rows = read_rows(csv_path)
    cells = sorted(
        {(r["bfm"], r["task"]) for r in rows if r["algo"] == algo and parse_env_id(r["task"])[0] == "pointmass_maze"}
    )
    cells = [(bfm, task) for bfm, task in cells if f"{algo}|{task}|{seed}" in latents]
    if not cells:
        return None
    fig, axes = plt.subplots(1, len(cells), figsize=(2.6 * len(cells), 2.9), squeeze=False)
    for ax, (bfm_path, task) in zip(axes[0], cells, strict=False):
        bfm = load_bfm(bfm_folder(bfm_path))
        z = torch.stack([infer_task_z(bfm, task), torch.as_tensor(latents[f"{algo}|{task}|{seed}"])])
        envs = gym.make_vec(task, num_envs=2)
        obs, _ = envs.reset(seed=[7, 7])
        path, done = [obs[:, :2]], False
        with torch.no_grad():
            while not done:  # both episodes start from the same state and have the same length
                obs, _, terminated, truncated, _ = envs.step(bfm.act(obs, z).numpy())
                done = bool(terminated[0] or truncated[0])
                if not done:  # the vector env resets a finished episode in the same step
                    path.append(obs[:, :2])
        envs.close()
        path = np.stack(path)
        draw_maze(ax)
        ax.plot(path[:, 0, 0], path[:, 0, 1], color="tab:gray", lw=1.2, label="zero-shot")
        ax.plot(path[:, 1, 0], path[:, 1, 1], color="tab:red", lw=1.2, label=f"{algo} (seed {seed})")
        ax.scatter(*path[0, 0], color="black", s=12, zorder=4)
        ax.set_title(parse_env_id(task)[1], fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0][0].legend(fontsize=6, loc="lower left")
    fig.tight_layout()
    # Sweep labels such as "lola[learning_rate=0.1]" hold characters that break file names and markdown links.
    png = csv_path.with_name(f"trajectories_{re.sub(r'[^A-Za-z0-9_.-]+', '_', algo).strip('_')}.png")
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return png


def split_variants(rows: list[dict[str, Any]]) -> tuple[list[str], list[str]]:
    """(algorithms run on every task of the grid, variants run on only some of its tasks). IQMs
    over different tasks are not comparable, so the variants (e.g. a remedy tried on 3 of 7 tasks)
    get their own plot and table, next to their base algorithm on the same runs. An algorithm
    run on every task with fewer seeds (a costly baseline) stays with the others."""
    tasks = {algo: {r["task"] for r in rows if r["algo"] == algo} for algo in sorted({r["algo"] for r in rows})}
    largest = max(len(cells) for cells in tasks.values())
    full = [algo for algo, cells in tasks.items() if len(cells) == largest]
    return full, [algo for algo in tasks if algo not in full]


def improvement_lines(rows: list[dict[str, Any]], improvement: dict[str, dict[int, tuple[float, float, float]]]) -> list[str]:
    lines = ["| algo | episodes | IQM improvement % [95% CI] | mean return | runs in % |", "|---|---|---|---|---|"]
    for algo, points in improvement.items():
        for episodes in sorted({r["episodes"] for r in rows if r["algo"] == algo}):
            cell = [r for r in rows if r["algo"] == algo and r["episodes"] == episodes]
            finite = sum(np.isfinite(r["improvement_pct"]) for r in cell)
            iqm = points.get(episodes)
            text = f"{iqm[0]:+.1f} [{iqm[1]:+.1f}, {iqm[2]:+.1f}]" if iqm else "n/a"
            lines.append(
                f"| {algo} | {episodes} | {text} | {np.mean([r['return_mean'] for r in cell]):.1f} | {finite}/{len(cell)} |"
            )
    return lines


#: A line of the report after which its text is written by hand: :func:`write_report` keeps it.
HAND_WRITTEN_MARKER = (
    "<!-- Written by hand: benchmarks/adaptation.py keeps everything from this line on when it rewrites the report. -->"
)


def write_report(csv_path: Path, command: str) -> Path:
    """The markdown table (IQM improvement and return per algorithm and evaluation point) and
    the two plots (paper Figure 4 top and bottom); variants run on part of the grid get a third
    plot and a table beside their base algorithm on the same runs. Text written by hand after
    :data:`HAND_WRITTEN_MARKER` (which ends every report) in an existing report is kept; an
    existing report without the marker is renamed ``adaptation.earlier.md``, never overwritten."""
    from sb3_latent.envs import parse_env_id

    all_rows = read_rows(csv_path)
    full, variants = split_variants(all_rows)
    rows = [r for r in all_rows if r["algo"] in full]
    improvement = aggregate(rows, "improvement_pct")
    cosine = aggregate(rows, "cos_sim_zr")
    out_dir = csv_path.parent
    plot_curves(improvement, "improvement over zero-shot (%), IQM", out_dir / "improvement.png")
    plot_curves(cosine, "cos(z, z_r), IQM", out_dir / "cos_sim_zr.png")
    tasks = sorted({r["task"] for r in rows})
    seeds = sorted({r["seed"] for r in rows})
    lines = [
        "# Adaptation results",
        "",
        f"Command (the last one to write this report; `{csv_path.name}` holds the runs of every command given this folder): "
        f"`{command}`  ",
        f"Machine: {platform.machine()}, {platform.processor() or 'cpu'}; one torch thread per run. "
        f"{len(tasks)} tasks x {len(seeds)} seeds; CSV: `{csv_path.name}`.",
        "",
        "Improvement over zero-shot in %, IQM over tasks x seeds with a 95% bootstrap interval over the runs (pooled across "
        "tasks, not stratified) "
        "(rliable). Runs whose zero-shot return is below 1 in absolute value have no defined % and are left out of that "
        "column. "
        "A point is labelled with its budget in episodes (1000 env steps; 300 on HumEnv); an algorithm that learns in blocks "
        "(one LoLA update "
        "is its trajectories x lookahead steps) may pass a budget by up to one block (the last one too, unless it is a "
        "multiple of "
        "the block), so such a point can have had up to one block more interaction (the CSV's `env_steps` is exact). Each "
        "run used the torch matmul precision "
        "of the command that ran it, which the CSV does not record.",
        "",
        "![improvement](improvement.png) ![cosine](cos_sim_zr.png)",
        "",
        *improvement_lines(rows, improvement),
    ]
    if variants:
        cells = {(r["task"], r["seed"]) for r in all_rows if r["algo"] in variants}
        bases = {algo.split("[")[0] for algo in variants}
        variant_rows = [
            r for r in all_rows if (r["task"], r["seed"]) in cells and (r["algo"] in variants or r["algo"] in bases)
        ]
        variant_improvement = aggregate(variant_rows, "improvement_pct")
        plot_curves(variant_improvement, "improvement over zero-shot (%), IQM", out_dir / "improvement_variants.png")
        variant_tasks = sorted({parse_env_id(task)[1] for task, _ in cells})
        lines += [
            "",
            f"Variants run on part of the grid ({', '.join(variant_tasks)}), beside their base algorithm on the same runs:",
            "",
            "![variants](improvement_variants.png)",
            "",
            *improvement_lines(variant_rows, variant_improvement),
        ]
    rows = all_rows
    lines += [
        "",
        "Per task: zero-shot and final return, mean over seeds (min-max in brackets).",
        "",
        "| algo | task | seeds | episodes | zero-shot | final return |",
        "|---|---|---|---|---|---|",
    ]
    for algo in sorted({r["algo"] for r in rows}):
        for task in tasks:
            cell = [r for r in rows if r["algo"] == algo and r["task"] == task]
            if not cell:
                continue
            last = max(r["episodes"] for r in cell)
            final = np.array([r["return_mean"] for r in cell if r["episodes"] == last])
            zero = np.array([r["return_mean"] for r in cell if r["episodes"] == 0])
            lines.append(
                f"| {algo} | {parse_env_id(task)[1]} | {len(final)} | {last} "
                f"| {zero.mean():.1f} [{zero.min():.1f}-{zero.max():.1f}] "
                f"| {final.mean():.1f} [{final.min():.1f}-{final.max():.1f}] |"
            )
    for algo in sorted({r["algo"] for r in rows}):
        png = plot_maze_trajectories(csv_path, algo)
        if png is not None:
            lines += [
                "",
                f"Trajectories of the zero-shot policy (gray) and {algo}'s adapted latent (red), seed 0:",
                "",
                f"![trajectories]({png.name})",
            ]
    return write_keeping_hand_written(out_dir / "adaptation.md", "\n".join(lines))


def write_keeping_hand_written(report: Path, text: str) -> Path:
    """Write ``text`` to ``report``, then :data:`HAND_WRITTEN_MARKER` and whatever followed the
    marker in the existing report. An existing report without the marker is renamed
    ``<stem>.earlier.md`` (``_2``, ... if taken), never overwritten."""
    from sb3_latent.cli import unused_name

    hand_written = HAND_WRITTEN_MARKER + "\n"
    if report.exists():
        earlier = report.read_text()
        if HAND_WRITTEN_MARKER in earlier:
            hand_written = earlier[earlier.index(HAND_WRITTEN_MARKER) :]
        else:
            earlier_copy = unused_name(report.with_name(f"{report.stem}.earlier.md"))
            report.rename(earlier_copy)
            print(f"kept the earlier report as {earlier_copy}")
    # The marker ends every report, so the next rewrite keeps whatever is written below it.
    report.write_text(text + "\n\n" + hand_written)
    return report


def domain_of(task: str) -> str:
    from sb3_latent.envs import parse_env_id

    return parse_env_id(task)[0]


def run_key(row: dict[str, Any]) -> tuple[str, str, str, int]:
    """The run a CSV row belongs to: (BFM, task, algorithm, seed)."""
    return row["bfm"], row["task"], row["algo"], row["seed"]


def final_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each run's last evaluation: the row of its largest budget, per (BFM, task, algorithm, seed)."""
    last: dict[tuple, dict[str, Any]] = {}
    for row in rows:
        key = run_key(row)
        if key not in last or row["episodes"] > last[key]["episodes"]:
            last[key] = row
    return list(last.values())


def runs_below_zero_shot(rows: list[dict[str, Any]]) -> set[tuple]:
    """The runs, as (BFM, task, algorithm, seed), with an evaluation after their first update whose
    mean return is below zero-shot's spread: the mean minus the std of the run's own evaluation of
    pi_{z_r} at 0 episodes. A run without that evaluation, or without a defined improvement % (the
    benchmark's NaN where zero-shot is below 1 in absolute value), is never counted."""
    zero = {run_key(r): r for r in rows if r["episodes"] == 0 and np.isfinite(r["improvement_pct"])}
    below = set()
    for row in rows:
        key = run_key(row)
        if row["episodes"] > 0 and key in zero and row["return_mean"] < zero[key]["return_mean"] - zero[key]["return_std"]:
            below.add(key)
    return below


def summary_lines(rows: list[dict[str, Any]]) -> list[str]:
    """The summary table: per domain and BFM, then over all tasks, one line per algorithm at its
    final budget(s): runs, mean zero-shot and adapted return, the runs that fell below zero-shot's
    spread at some evaluation (:func:`runs_below_zero_shot`), IQM improvement % [95% CI]."""
    finals = final_rows(rows)
    below = runs_below_zero_shot(rows)
    groups = sorted({(domain_of(r["task"]), r["bfm"]) for r in finals})
    lines = [
        "| domain (BFM) | algo | episodes | tasks | runs | zero-shot | adapted | runs ever below "
        "| IQM improvement % [95% CI] |",
        "|---|---|---|---:|---:|---:|---:|---:|---|",
    ]
    for group in [*groups, None]:
        cell = finals if group is None else [r for r in finals if (domain_of(r["task"]), r["bfm"]) == group]
        label = "all" if group is None else f"{group[0]} (`{group[1]}`)"
        for algo in sorted({r["algo"] for r in cell}):
            runs = [r for r in cell if r["algo"] == algo]
            values = np.array([r["improvement_pct"] for r in runs])
            values = values[np.isfinite(values)]
            text = "n/a"
            if len(values) >= MIN_RUNS_FOR_INTERVAL:
                iqm, low, high = iqm_interval(values)
                text = f"{iqm:+.1f} [{low:+.1f}, {high:+.1f}]"
            elif len(values):
                text = f"{iqm_interval(values)[0]:+.1f} ({len(values)} run{'s' * (len(values) > 1)}: no interval)"
            lines.append(
                f"| {label} | {algo} | {'/'.join(str(e) for e in sorted({r['episodes'] for r in runs}))} "
                f"| {len({r['task'] for r in runs})} | {len(runs)} | {np.mean([r['zero_shot'] for r in runs]):.1f} "
                f"| {np.mean([r['return_mean'] for r in runs]):.1f} "
                f"| {sum(run_key(r) in below for r in runs)} | {text} |"
            )
    return lines


def plot_domains(rows: list[dict[str, Any]], png: Path) -> None:
    """One panel per domain: the improvement curves (IQM, 95% band) of the algorithms run on
    the whole of that domain's grid (variants on part of it are left out)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    domains = sorted({domain_of(r["task"]) for r in rows})
    fig, axes = plt.subplots(1, len(domains), figsize=(4.2 * len(domains), 3.3), squeeze=False)
    for ax, domain in zip(axes[0], domains, strict=True):
        cell = [r for r in rows if domain_of(r["task"]) == domain]
        full, _ = split_variants(cell)
        draw_curves(ax, aggregate([r for r in cell if r["algo"] in full]), "improvement over zero-shot (%), IQM")
        ax.set_title(domain, fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)


def write_summary(
    grids: list[Path], out: Path, command: str, budget: int | None = None, algos: list[str] | None = None
) -> Path:
    """The summary of the grids' ``runs.csv`` files as ``out`` (markdown) and ``<out stem>.png``.

    :param budget: if given, each run is cut at its evaluations up to this many episodes (runs
        with a larger budget are summarised at their evaluation at or before it)
    :param algos: if given, only these algorithm labels (as in the CSV, variants included)

    A run (BFM, task, algorithm, seed) in several grids is taken from the first of them that holds
    it; the summary lists such runs.
    """
    rows: list[dict[str, Any]] = []
    source: dict[tuple, Path] = {}
    repeated: dict[tuple, list[Path]] = {}
    for grid in dict.fromkeys(grids):
        csv_path = grid / "runs.csv"
        if not csv_path.is_file():
            raise FileNotFoundError(f"{grid}: no runs.csv (a folder written by benchmarks/adaptation.py --out)")
        for row in read_rows(csv_path):
            key = run_key(row)
            if source.setdefault(key, grid) == grid:
                rows.append(row)
            elif grid not in repeated.setdefault(key, [source[key]]):
                repeated[key].append(grid)
    if algos is not None:
        missing = sorted(set(algos) - {r["algo"] for r in rows})
        if missing:
            raise ValueError(f"--algos: no run of {missing} in the grids' runs.csv files")
        rows = [r for r in rows if r["algo"] in algos]
        repeated = {key: where for key, where in repeated.items() if key[2] in algos}
    if budget is not None:
        if budget < 1:
            raise ValueError(f"--budget must be at least 1 episode, got {budget}")
        rows = [r for r in rows if r["episodes"] <= budget]
    out.parent.mkdir(parents=True, exist_ok=True)
    png = out.with_suffix(".png")
    plot_domains(rows, png)
    lines = [
        "# Adaptation results by domain",
        "",
        f"Command: `{command}`  ",
        f"Machine: {platform.machine()}, {platform.processor() or 'cpu'}. Grids: "
        + ", ".join(f"`{grid}`" for grid in grids)
        + " (each grid's `adaptation.md` has its commands, curves and per-task returns).",
        "",
        (
            "Each run's last evaluation (its budget in episodes)"
            if budget is None
            else f"Each run's last evaluation at or before {budget} episodes"
        )
        + (f", of {', '.join(f'`{a}`' for a in algos)} only" if algos is not None else "")
        + "; returns are means over runs; the improvement over "
        "zero-shot in % is rliable's IQM over the runs (tasks x seeds pooled) with a 95% bootstrap interval (none "
        f"below {MIN_RUNS_FOR_INTERVAL} runs with a defined %). Runs whose zero-shot return is below 1 in absolute "
        "value have no defined % and are left out of that column and of `runs ever below`. A row covers the tasks its "
        "algorithm ran (its `tasks` column): a variant run on part of a domain is not comparable with a row over all "
        "of it. Zero-shot is "
        "each run's own evaluation of its initial policy (pi_{z_r}) before any update (the same env seeds, under its "
        "command's matmul precision), so it differs a little between algorithms; each % compares a run with its own "
        "zero-shot. `runs ever below` counts the runs with an evaluation below zero-shot's spread (its mean minus its "
        "std over the evaluation episodes).",
        "",
        *(
            [
                "Runs in more than one grid, each taken from the first: "
                + "; ".join(
                    f"{algo} on {task}, seed {seed} ({', '.join(f'`{g}`' for g in where)})"
                    for (_, task, algo, seed), where in sorted(repeated.items())
                )
                + ".",
                "",
            ]
            if repeated
            else []
        ),
        f"![improvement by domain]({png.name})",
        "",
        *summary_lines(rows),
    ]
    return write_keeping_hand_written(out, "\n".join(lines))


def main(argv: list[str] | None = None) -> None:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("grids", nargs="+", type=Path, help="folders written by benchmarks/adaptation.py --out")
    parser.add_argument("--out", type=Path, required=True, help="the summary's markdown file")
    parser.add_argument("--budget", type=int, help="summarise every run at its last evaluation up to this many episodes")
    parser.add_argument("--algos", help="comma-separated algorithm labels of runs.csv to keep (variants included)")
    args = parser.parse_args(argv)
    algos = None if args.algos is None else [a.strip() for a in re.split(r",(?![^\[]*\])", args.algos)]
    print(f"wrote {write_summary(args.grids, args.out, 'python ' + ' '.join(sys.argv), args.budget, algos)}")


if __name__ == "__main__":
    run_cli(main)
