"""Rewards nobody trained the BFMs for: one per domain, zero-shot vs LoLA after 20 episodes.

    python benchmarks/custom_rewards.py --domains pointmass_maze
    python benchmarks/custom_rewards.py --domains walker cheetah quadruped   # once <domain>_fb is shipped

Importing this module registers the four tasks (:func:`sb3_latent.envs.register_task`), so it is
also a ``--gym-packages`` module: ``PYTHONPATH=benchmarks python -m sb3_latent.train --gym-packages
custom_rewards --algo lola --env sb3_latent/walker-walk_backward-latent-v0``.

Each run follows the adaptation protocol of ``benchmarks/adaptation.py`` (LoLA with
``zoo_hyperparams/lola.yml``'s ``default``, on the shipped model ``<domain>_fb``): the return of
the zero-shot latent, then of LoLA's latent after 20 episodes of interaction (lookahead rollouts
included), each over 10 evaluation episodes. The runs land in ``<out>/runs.csv`` (a restart skips
the finished ones, and runs of earlier commands are kept), the report in ``<out>.md``.
"""

from __future__ import annotations

import argparse
import platform
import sys
from pathlib import Path

import numpy as np
from adaptation import RunSpec, exit_if_failed, run_grid
from adaptation_report import read_rows
from dm_control.utils.rewards import tolerance

from sb3_latent.bfm.pretrained import PRETRAINED_DIR
from sb3_latent.cli import ArgumentParser, run_cli
from sb3_latent.envs import env_id, pointmass, register_task

#: The centre of the gap between the two left rooms of the maze (the agent fits there from x = -0.29 to -0.19).
LEFT_GAP = np.array([-0.24, 0.0])


def gap_reward(position: np.ndarray, action: np.ndarray) -> np.ndarray:
    """Pointmass at the centre of the left wall's gap, with small controls (the built-in reach rewards' shape).

    :param position: ``[N, 2]``
    :param action: ``[N, 2]``
    :return: ``[N]``
    """
    distance = np.linalg.norm(position - LEFT_GAP, axis=1)
    near = tolerance(distance, bounds=(0, pointmass.TARGET_RADIUS), margin=pointmass.DEFAULT_REACH_MARGIN)
    small_control = tolerance(action, margin=1, value_at_margin=0, sigmoid="quadratic").mean(axis=1)
    return near * (small_control + 4) / 5


def pointmass_left_gap(physics, action: np.ndarray) -> float:
    return float(gap_reward(physics.data.qpos[None], action[None])[0])


def walker_walk_backward(physics, action: np.ndarray) -> float:
    """The stock walker walk reward (stand, then move at >= 1 m/s), moving backwards."""
    standing = tolerance(physics.torso_height(), bounds=(1.2, float("inf")), margin=0.6)
    upright = (1 + physics.torso_upright()) / 2
    stand = (3 * standing + upright) / 4
    move = tolerance(
        -physics.horizontal_velocity(), bounds=(1, float("inf")), margin=0.5, value_at_margin=0.5, sigmoid="linear"
    )
    return stand * (5 * move + 1) / 6


def cheetah_speed_5(physics, action: np.ndarray) -> float:
    """Cheetah forward at 5 m/s: 1 at exactly 5, 0 at standstill and at 10 (the run task's speed)."""
    return tolerance(physics.speed(), bounds=(5, 5), margin=5, value_at_margin=0, sigmoid="linear")


def quadruped_turn_in_place(physics, action: np.ndarray) -> float:
    """Quadruped upright, turning left about its own z-axis at >= 1 rad/s, its torso staying put."""
    upright = tolerance(physics.torso_upright(), bounds=(1, float("inf")), margin=2, value_at_margin=0, sigmoid="linear")
    yaw_rate = physics.named.data.sensordata["imu_gyro"][2]
    turn = tolerance(yaw_rate, bounds=(1, float("inf")), margin=1, value_at_margin=0, sigmoid="linear")
    still = tolerance(np.linalg.norm(physics.torso_velocity()[:2]), bounds=(0, 0.2), margin=0.5)
    return upright * turn * still


#: domain -> (task name, what it asks)
TASKS = {
    "pointmass_maze": ("reach_left_gap", "reach the centre of the gap between the two left rooms, (-0.24, 0)"),
    "walker": ("walk_backward", "the walk reward (stand, move at >= 1 m/s) moving backwards"),
    "cheetah": ("speed_5", "run forward at 5 m/s (1 at 5, 0 at 0 and 10)"),
    "quadruped": ("turn_in_place", "upright, yaw rate >= 1 rad/s, torso speed <= 0.2 m/s"),
}
register_task(
    "pointmass_maze", "reach_left_gap", pointmass_left_gap, lambda states, actions: gap_reward(states[:, :2], actions)
)
register_task("walker", "walk_backward", walker_walk_backward)
register_task("cheetah", "speed_5", cheetah_speed_5)
register_task("quadruped", "turn_in_place", quadruped_turn_in_place)


def shipped_model(domain: str) -> str:
    """The name of the domain's shipped FB model."""
    return f"{domain}_fb"


def write_report(csv_path: Path, report: Path, command: str, eval_episodes: int) -> None:
    """Zero-shot and LoLA returns per task: mean over seeds, min-max in brackets.

    :param eval_episodes: the evaluation episodes of the command's runs, for the text
    """
    rows = read_rows(csv_path)
    lines = [
        "# Custom rewards: zero-shot vs LoLA",
        "",
        f"Command (the last one to write this report; `{csv_path.relative_to(report.parent)}` holds the runs of every "
        f"command): `{command}`  ",
        f"Machine: {platform.machine()}, {platform.processor() or 'cpu'}; one torch thread per run.",
        "",
        "Rewards that are not among the 19 built-in tasks, written as Python functions of the physics and registered with "
        "`sb3_latent.envs.register_task` (`benchmarks/custom_rewards.py`). Per task, the shipped FB model of its domain; the "
        "return (max 1000) of the zero-shot latent and of LoLA's latent after the given episodes of interaction "
        "(1000 env steps each, lookahead rollouts included; `zoo_hyperparams/lola.yml`'s `default`), "
        f"each over {eval_episodes} evaluation episodes; mean over seeds, min-max in brackets.",
        "",
        "| domain | task | asks for | model | seeds | zero-shot | episodes | LoLA | change |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for domain, (name, asks) in TASKS.items():
        cell = [r for r in rows if r["task"] == env_id(domain, name) and r["algo"] == "lola"]
        if not cell:
            continue
        last = max(r["episodes"] for r in cell)
        zero = np.array([r["return_mean"] for r in cell if r["episodes"] == 0])
        final = np.array([r["return_mean"] for r in cell if r["episodes"] == last])
        change = f"{100 * (final.mean() - zero.mean()) / zero.mean():+.0f}%" if zero.mean() >= 1 else "n/a"
        lines.append(
            f"| {domain} | {name} | {asks} | {cell[0]['bfm']} | {len(final)} "
            f"| {zero.mean():.1f} [{zero.min():.1f}-{zero.max():.1f}] "
            f"| {last} | {final.mean():.1f} [{final.min():.1f}-{final.max():.1f}] | {change} |"
        )
    report.write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> None:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    shipped = [domain for domain in TASKS if (PRETRAINED_DIR / shipped_model(domain) / "config.json").is_file()]
    parser.add_argument(
        "--domains",
        nargs="+",
        choices=list(TASKS),
        default=shipped,
        help=f"domains to run (default: those with a shipped <domain>_fb: {', '.join(shipped)})",
    )
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/custom_rewards"))
    args = parser.parse_args(argv)
    missing = [domain for domain in args.domains if domain not in shipped]
    if missing:
        models = ", ".join(map(shipped_model, missing))
        parser.error(f"--domains {' '.join(missing)}: no shipped model {models} in {PRETRAINED_DIR}")
    specs = [
        RunSpec(
            bfm=shipped_model(domain),
            task=env_id(domain, TASKS[domain][0]),
            algo="lola",
            seed=seed,
            episodes=args.episodes,
            eval_every=args.episodes,
            eval_episodes=args.eval_episodes,
        )
        for domain in args.domains
        for seed in range(args.seeds)
    ]
    args.out.mkdir(parents=True, exist_ok=True)
    csv_path = args.out / "runs.csv"
    failures = run_grid(specs, csv_path)
    if csv_path.exists():
        report = args.out.with_suffix(".md")
        write_report(csv_path, report, "python " + " ".join(sys.argv), args.eval_episodes)
        print(report.read_text())
    exit_if_failed(failures)


if __name__ == "__main__":
    run_cli(main)
