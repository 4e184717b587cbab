"""Rank the variants of a hyperparameter sweep made by ``benchmarks/adaptation.py --set ...``.

Reads the grid's ``runs.csv`` and prints a markdown table: one row per variant (the overrides
in its ``algo`` label, e.g. ``lola[learning_rate=0.15,lookahead_horizon=250]``), ranked by
its final return minus zero-shot averaged over tasks and seeds (absolute, because % gains are
undefined where zero-shot is 0), with the final return on each task.

Usage: ``python benchmarks/rank_sweep.py benchmarks/results/lola_sweep/runs.csv [--top N]``
"""

from __future__ import annotations

import csv
import re
from collections import defaultdict
from pathlib import Path

import numpy as np

from sb3_latent.cli import ArgumentParser, run_cli

LABEL = re.compile(r"^(?P<algo>[^\[]+)(\[(?P<overrides>.*)\])?$")


def parse_label(label: str) -> tuple[str, dict[str, str]]:
    """``"lola[learning_rate=0.15,reset_prob=0]"`` -> ``("lola", {"learning_rate": "0.15", "reset_prob": "0"})``."""
    match = LABEL.match(label)
    if match is None:
        raise ValueError(f"not a run label: {label!r}")
    overrides = match.group("overrides")
    return match.group("algo"), dict(item.split("=", 1) for item in overrides.split(",")) if overrides else {}


def task_order(task: str) -> tuple[int, str]:
    """Sort key: a registered id's place in its domain's task list (the order of the paper's
    tables), other names after them by name."""
    from sb3_latent.envs import TASKS, parse_env_id

    try:
        domain, name = parse_env_id(task)
        return TASKS[domain].index(name), ""
    except (KeyError, ValueError):
        return len(max(TASKS.values(), key=len)), task


def final_rows(csv_path: Path) -> list[dict[str, str]]:
    """The last evaluation row of every (variant, task, seed) run."""
    with csv_path.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise SystemExit(f"{csv_path}: no runs")
    last: dict[tuple[str, str, str], dict[str, str]] = {}
    for row in rows:
        key = (row["algo"], row["task"], row["seed"])
        if key not in last or int(row["episodes"]) > int(last[key]["episodes"]):
            last[key] = row
    return list(last.values())


def rank_table(csv_path: Path, top: int | None = None) -> str:
    """The ranked markdown table of the sweep in ``csv_path``."""
    finals = final_rows(csv_path)
    tasks = sorted(dict.fromkeys(row["task"] for row in finals), key=task_order)
    gains: dict[str, list[float]] = defaultdict(list)
    returns: dict[tuple[str, str], list[float]] = defaultdict(list)
    zero_shot: dict[str, list[float]] = defaultdict(list)
    for row in finals:
        gains[row["algo"]].append(float(row["return_mean"]) - float(row["zero_shot"]))
        returns[(row["algo"], row["task"])].append(float(row["return_mean"]))
        zero_shot[row["task"]].append(float(row["zero_shot"]))
    ranked = sorted(gains, key=lambda label: -np.mean(gains[label]))[:top]
    keys = list(dict.fromkeys(key for label in ranked for key in parse_label(label)[1]))
    short = [task.split("-", 1)[-1].removesuffix("-v0") for task in tasks]
    lines = [
        "zero-shot: " + ", ".join(f"{name} {np.mean(zero_shot[task]):.1f}" for name, task in zip(short, tasks, strict=False)),
        "",
        "| rank | " + " | ".join(keys) + " | mean gain | " + " | ".join(short) + " |",
        "|---" * (2 + len(keys) + len(tasks)) + "|",
    ]
    for rank, label in enumerate(ranked, 1):
        overrides = parse_label(label)[1]
        cells = [overrides.get(key, "default") for key in keys]
        per_task = [f"{np.mean(returns[(label, task)]):.0f}" if returns[(label, task)] else "" for task in tasks]
        lines.append(f"| {rank} | " + " | ".join(cells) + f" | {np.mean(gains[label]):+.1f} | " + " | ".join(per_task) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs_csv", type=Path)
    parser.add_argument("--top", type=int, default=None, help="print only the best N variants")
    args = parser.parse_args(argv)
    if not args.runs_csv.exists():
        raise SystemExit(f"{args.runs_csv}: no such file")
    print(rank_table(args.runs_csv, args.top))


if __name__ == "__main__":
    run_cli(main)
