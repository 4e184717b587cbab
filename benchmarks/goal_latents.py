"""
Does an FB model hold a policy that reaches a task's target, even where pi_{z_r} does not?

FB trains pi_z for goal latents z = project(B(g)) as well as for random ones (the z prior's
goal mixing), so project(B(g)) for a state g at the target is the model's own goal-reaching
policy for g. For each reach task this benchmark takes the ``--goals`` states of the model's
inference buffer with the highest task reward, runs pi_{project(B(g))} for one episode each
(the i-th goal from the i-th start state of ``reset(seed=0)``), and reports their returns next
to those of z_r = project(E[r B]) from the same starts.

Usage::

    python benchmarks/goal_latents.py [--bfm pointmass_maze_fb] [--goals 10]
        [--out benchmarks/results/goal_latents.md]
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch

import sb3_latent  # noqa: F401  (registers the ids)
from sb3_latent.bfm import FBModel, infer_task_z, load_bfm
from sb3_latent.bfm.pretrained import bfm_folder
from sb3_latent.bfm.zero_shot import evaluate_latents
from sb3_latent.cli import ArgumentParser, run_cli
from sb3_latent.envs import TASKS, env_id, relabel


def goal_rows(bfm: FBModel, domain: str, tasks: list[str], n_goals: int) -> list[str]:
    """One markdown row per task: the returns of the goal latents of its best-rewarded buffer states against z_r's."""
    buffer = bfm.inference_buffer
    rows = []
    for task in tasks:
        task_id = env_id(domain, task)
        reward = relabel(task_id, buffer.next_physics, buffer.action)
        best = np.argsort(-reward)[:n_goals]
        with torch.no_grad():
            z_goal = bfm.project_z(
                bfm.backward_net(torch.as_tensor(np.asarray(buffer.next_observation)[best], dtype=torch.float32))
            )
            z_r = infer_task_z(bfm, task_id).reshape(-1)
        zero_shot = evaluate_latents(bfm, task_id, z_r, n_episodes=n_goals)
        returns = evaluate_latents(bfm, task_id, z_goal, n_episodes=n_goals)
        cos = torch.nn.functional.cosine_similarity(z_goal, z_r.expand_as(z_goal)).mean().item()
        reached = int((returns > 1.0).sum())  # reach returns far from the target are ~1e-9, not 0
        rows.append(
            f"| {task} | {reward[best].min():.2f} | {zero_shot.mean():.1f} | {returns.mean():.1f} | "
            f"{returns.min():.0f} - {returns.max():.0f} | {reached} / {n_goals} | {cos:.2f} |"
        )
        print(rows[-1], flush=True)
    return rows


def main(argv: list[str] | None = None) -> str:
    parser = ArgumentParser(description=__doc__.split("\n\n")[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bfm", default="pointmass_maze_fb", help="a shipped model's name or an FB checkpoint folder")
    parser.add_argument("--goals", type=int, default=10, help="goal states (and episodes) per task")
    parser.add_argument("--tasks", default=None, help="comma-separated reach tasks (default: every reach task of the domain)")
    parser.add_argument("--out", default="benchmarks/results/goal_latents.md")
    args = parser.parse_args(argv)
    if args.goals < 1:
        parser.error(f"--goals={args.goals}: expected >= 1")
    path = bfm_folder(args.bfm)
    bfm = load_bfm(path)
    if not isinstance(bfm, FBModel):
        parser.error(
            f"--bfm {args.bfm}: the goal latents project(B(g)) need FB's backward network B; this checkpoint holds a "
            f"{type(bfm).__name__}"
        )
    if bfm.inference_buffer is None or len(bfm.inference_buffer) < args.goals:
        held = 0 if bfm.inference_buffer is None else len(bfm.inference_buffer)
        parser.error(f"--bfm {args.bfm}: its inference buffer holds {held} states, fewer than --goals={args.goals}")
    domain = bfm.domain
    if domain not in TASKS:
        parser.error(f"--bfm {args.bfm}: its config.json names domain {domain!r}, not one of {sorted(TASKS)}")
    tasks = args.tasks.split(",") if args.tasks else [task for task in TASKS[domain] if task.startswith("reach_")]
    unknown = sorted(set(tasks) - set(TASKS[domain]))
    if unknown:
        parser.error(f"--tasks: {unknown} are not tasks of {domain} ({', '.join(TASKS[domain])})")
    torch.set_num_threads(2)
    rows = goal_rows(bfm, domain, tasks, args.goals)
    command = " ".join(
        shlex.quote(a) for a in ["python", "benchmarks/goal_latents.py", *(sys.argv[1:] if argv is None else argv)]
    )
    text = "\n".join(
        [
            f"# Goal latents project(B(g)) against z_r on `{args.bfm}`",
            "",
            f"- command: `{command}`",
            f"- date: {time.strftime('%Y-%m-%d %H:%M:%S %Z')}",
            f"- goals: the {args.goals} states of the inference buffer with the highest task reward; one episode each,",
            "  the i-th goal from the i-th start of `reset(seed=0)`; z_r's episodes use the same starts.",
            "",
            "| task | lowest goal reward | z_r mean return | goal latents mean | goal latents min - max | goals reaching "
            "(return > 1) | mean cos(z_g, z_r) |",
            "|---|---:|---:|---:|---:|---:|---:|",
            *rows,
            "",
        ]
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print("\n" + text)
    return text


if __name__ == "__main__":
    run_cli(main)
