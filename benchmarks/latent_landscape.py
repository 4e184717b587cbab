"""
How sharp is each task's zero-shot peak? The return of pi_z for latents drawn around z_r.

LoLA ascends the Gaussian-smoothed return J_sigma(mu) = E_eps[R(project(mu + sigma eps))]
(paper Eq. ``lola_loss``), not R(mu) itself. Where R has a narrow peak at z_r, J_sigma(z_r) is
far below R(z_r) and its gradient can lead away from the peak: LoLA then lowers the return of
its mean policy. For each task and each sigma this benchmark draws ``--latents`` latents
project(z_r + sigma eps), runs each for one episode (the i-th latent from the i-th start state
of ``reset(seed=0)``, the same starts as z_r's episodes), and reports their returns next to
R(z_r).

Usage::

    python benchmarks/latent_landscape.py [--bfm pointmass_maze_fb] [--tasks square,loop]
        [--sigmas 0.05,0.1,0.25,0.5] [--latents 20] [--out benchmarks/results/latent_landscape.md]
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

import torch

import sb3_latent  # noqa: F401  (registers the ids)
from sb3_latent.bfm import infer_task_z, load_bfm
from sb3_latent.bfm.pretrained import bfm_folder
from sb3_latent.bfm.zero_shot import evaluate_latents
from sb3_latent.cli import ArgumentParser, run_cli
from sb3_latent.envs import TASKS, env_id


def landscape_rows(bfm, domain: str, tasks: list[str], sigmas: list[float], n_latents: int, seed: int) -> list[str]:
    """One markdown row per (task, sigma): the returns of the perturbed latents against R(z_r)."""
    generator = torch.Generator().manual_seed(seed)
    rows = []
    for task in tasks:
        task_id = env_id(domain, task)
        z_r = torch.as_tensor(infer_task_z(bfm, task_id), dtype=torch.float32).reshape(-1)
        # z_r goes through the batched projection the perturbed latents take, so that sigma = 0
        # reproduces its episodes bit for bit.
        zero_shot = evaluate_latents(bfm, task_id, bfm.project_z(z_r.expand(n_latents, -1)), n_episodes=n_latents)
        rows.append(f"| {task} | 0 (z_r) | 1.000 | {zero_shot.mean():.1f} | {zero_shot.min():.0f} - {zero_shot.max():.0f} | |")
        for sigma in sigmas:
            noise = torch.randn(n_latents, z_r.numel(), generator=generator)
            z = bfm.project_z(z_r + sigma * noise)
            cos = torch.nn.functional.cosine_similarity(z, z_r.expand_as(z)).mean().item()
            returns = evaluate_latents(bfm, task_id, z, n_episodes=n_latents)
            # Paired with z_r's episode from the same start (the starts' own spread cancels), by
            # more than 1: the reach rewards leave returns of ~1e-9 far from their target.
            above = (returns > zero_shot + 1.0).mean()
            rows.append(
                f"| {task} | {sigma:g} | {cos:.3f} | {returns.mean():.1f} | {returns.min():.0f} - {returns.max():.0f} | "
                f"{above:.0%} |"
            )
            print(rows[-1], flush=True)
    return rows


def main(argv: list[str] | None = None) -> str:
    parser = ArgumentParser(description=__doc__.split("\n\n")[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bfm", default="pointmass_maze_fb", help="a shipped model name or a checkpoint folder")
    parser.add_argument("--domain", default="pointmass_maze")
    parser.add_argument("--tasks", default=None, help="comma-separated task names (default: all of the domain)")
    parser.add_argument(
        "--sigmas", default="0.05,0.1,0.25,0.5", help="comma-separated standard deviations of the latent noise"
    )
    parser.add_argument("--latents", type=int, default=20, help="latents per sigma (one episode each)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the latent noise")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--out", default="benchmarks/results/latent_landscape.md")
    args = parser.parse_args(argv)
    if args.domain not in TASKS:
        raise SystemExit(f"--domain {args.domain!r}: expected one of {sorted(TASKS)}")
    tasks = args.tasks.split(",") if args.tasks else list(TASKS[args.domain])
    unknown = [task for task in tasks if task not in TASKS[args.domain]]
    if unknown:
        raise SystemExit(f"--tasks: {unknown} are not tasks of {args.domain} ({list(TASKS[args.domain])})")
    try:
        sigmas = [float(s) for s in args.sigmas.split(",")]
    except ValueError:
        raise SystemExit(f"--sigmas {args.sigmas!r}: expected comma-separated numbers") from None
    if args.latents < 2:
        raise SystemExit(f"--latents must be at least 2, got {args.latents}")
    torch.set_num_threads(args.threads)
    bfm = load_bfm(bfm_folder(args.bfm))

    start = time.perf_counter()
    rows = landscape_rows(bfm, args.domain, tasks, sigmas, args.latents, args.seed)
    lines = [
        "# The return of pi_z around z_r",
        "",
        f"Command: `{' '.join(shlex.quote(a) for a in ['python', *sys.argv])}` "
        f"({time.strftime('%Y-%m-%d')}, {time.perf_counter() - start:.0f} s on this machine). BFM: `{args.bfm}`.",
        "",
        f"Each row: {args.latents} latents project(z_r + sigma eps), one episode each (latent i from start i of "
        "`reset(seed=0)`); the z_r row runs z_r from the same starts. `mean` estimates LoLA's smoothed objective "
        "J_sigma at mu = z_r; `above` is the share of latents whose return beats z_r's from the same start by more than 1.",
        "",
        "| task | sigma | mean cos to z_r | mean return | min - max | above |",
        "|---|---|---|---|---|---|",
        *rows,
        "",
    ]
    text = "\n".join(lines)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"written to {out}")
    return text


if __name__ == "__main__":
    run_cli(main)
