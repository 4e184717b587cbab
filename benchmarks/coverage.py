"""Pointmass-maze coverage of each explorer at the same step budget.

Collects ``--episodes`` episodes of 1000 steps with each explorer (random, hold, hold with
uniform starts, rnd) into a temporary directory, then writes ``<results>/coverage.md`` (grid
coverage, room shares, wall time) and one ``coverage_<explorer>.png`` per explorer::

    python benchmarks/coverage.py --episodes 50
"""

import shlex
import sys
import tempfile
import time
from pathlib import Path

import torch as th

from sb3_latent.cli import ArgumentParser, run_cli
from sb3_latent.data.collect import CollectConfig, collect
from sb3_latent.data.coverage import coverage_report, plot_positions, positions
from sb3_latent.data.exorl import load_transitions

# (label, explorer, start)
VARIANTS = [
    ("random", "random", None),
    ("hold", "hold", None),
    ("hold --start uniform", "hold", "uniform"),
    ("rnd", "rnd", None),
]


def main(argv: list[str] | None = None) -> None:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=50, help="episodes of 1000 steps per explorer")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--results", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args(argv)
    th.set_num_threads(1)

    rows = []
    with tempfile.TemporaryDirectory(prefix="sb3_latent_coverage_") as data_dir:
        for label, explorer, start in VARIANTS:
            config = CollectConfig(
                domain="pointmass_maze",
                explorer=explorer,
                episodes=args.episodes,
                out=Path(data_dir),
                start=start,
                seed=args.seed,
            )
            result = collect(config)
            xy = positions(load_transitions(config.buffer_dir))
            report = coverage_report(xy)
            slug = config.buffer_dir.parent.name
            shares = " / ".join(f"{share:.3f}" for share in report.room_shares)
            title = f"{label}: {report.steps} steps, coverage {report.coverage:.2f}"
            plot_positions(xy, args.results / f"coverage_{slug}.png", title=title)
            rows.append(
                f"| {label} | {report.steps} | {report.coverage:.3f} | "
                + " | ".join(f"{share:.3f}" for share in report.room_shares)
                + f" | {result.wall_time:.1f} | ![{slug}](coverage_{slug}.png) |"
            )
            print(f"{label}: coverage {report.coverage:.3f}, rooms {shares}, {result.wall_time:.1f} s", flush=True)

    command = "python " + " ".join(shlex.quote(arg) for arg in [Path(sys.argv[0]).as_posix(), *sys.argv[1:]])
    text = (
        f"""# Pointmass-maze coverage by explorer

Each explorer collected {args.episodes} episodes of 1000 steps (seed {args.seed}) with
`sb3_latent.data.collect`; positions are the next observations of every transition.
Coverage: fraction of a 20 x 20 grid over the arena [-0.3, 0.3]^2 visited (cells inside
the walls included). Rooms: share of states in top-left (the task start room) / top-right /
bottom-left / bottom-right. Wall time: collection only, torch on 1 thread, on a 2-core
machine shared with other jobs ({time.strftime("%Y-%m-%d")}).

Command: `{command}`

| explorer | steps | coverage | TL | TR | BL | BR | wall time (s) | positions |
|---|---|---|---|---|---|---|---|---|
"""
        + "\n".join(rows)
        + "\n"
    )
    args.results.mkdir(parents=True, exist_ok=True)
    (args.results / "coverage.md").write_text(text)
    print(f"wrote {args.results / 'coverage.md'}")


if __name__ == "__main__":
    run_cli(main)
