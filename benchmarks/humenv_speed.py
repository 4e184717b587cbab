"""HumEnv throughput: single env, batched env, and LoLA's env steps/s against raw single-env
stepping in the same run, with a Meta Motivo-format model of the S-1 shapes (FB-CPR, 24.5M
numbers) built with random weights: its forward cost, not its behaviour, is what is measured.

Usage: ``python benchmarks/humenv_speed.py --out benchmarks/results/humenv_speed.md``
"""

from __future__ import annotations

import datetime
import platform
import time

import gymnasium as gym
import numpy as np
import torch
from fps import raw_batched, raw_single

import sb3_latent  # noqa: F401  (registers the ids)
from sb3_latent import LoLA
from sb3_latent.bfm import InferenceBuffer
from sb3_latent.bfm.metamotivo import random_metamotivo, s1_archi
from sb3_latent.cli import ArgumentParser, run_cli
from sb3_latent.envs import env_id


def random_buffer(id: str, steps: int) -> InferenceBuffer:
    """Transitions of uniform random actions (for reward inference of the random model)."""
    env = gym.make(id, state_init="Fall")
    obs, _ = env.reset(seed=0)
    rows: dict[str, list[np.ndarray]] = {name: [] for name in InferenceBuffer.field_names()}
    for action in np.random.default_rng(1).uniform(-1, 1, (steps, 69)).astype(np.float32):
        next_obs, _, _, truncated, _ = env.step(action)
        for name, value in zip(rows, (obs, action, next_obs, env.unwrapped.get_state()), strict=False):
            rows[name].append(value)
        obs = env.reset()[0] if truncated else next_obs
    return InferenceBuffer(**{name: np.stack(value) for name, value in rows.items()})


def lola_rate(id: str, bfm, updates: int, lookahead: int) -> tuple[int, float]:
    """LoLA's env steps and env steps/s (rollouts, the batched S-1 policy and the bootstrap
    included) over ``updates`` updates of 10 trajectories, after one warm-up update."""
    model = LoLA("BFMPolicy", gym.make(id.replace("-v0", "-latent-v0"), bfm=bfm), lookahead_horizon=lookahead, seed=0)
    per_update = model.n_trajectories * lookahead
    model.learn(per_update)  # warm-up: tracing the policy, first allocations
    start, before = time.perf_counter(), model.num_timesteps
    model.learn(updates * per_update, reset_num_timesteps=False)
    steps = model.num_timesteps - before
    return steps, steps / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> None:
    parser = ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="move-ego-0-2")
    parser.add_argument("--steps", type=int, default=3000, help="env steps of each raw measurement")
    parser.add_argument("--lola-updates", type=int, default=3)
    parser.add_argument("--lookahead", type=int, default=100)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default=None, help="write the table there (markdown)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    id = env_id("humenv", args.task)
    bfm = random_metamotivo(358, 69, s1_archi(), seed=0)
    bfm.set_inference_buffer(random_buffer(id, 500))
    n_numbers = sum(t.numel() for t in bfm.state_dict().values())

    single = raw_single(id, args.steps, warmup=100, windows=1)[0]
    batched = raw_batched(id, args.steps, warmup=100, windows=1, num_envs=10)[0]
    lola_steps, lola = lola_rate(id, bfm, args.lola_updates, args.lookahead)
    single_after = raw_single(id, args.steps, warmup=100, windows=1)[
        0
    ]  # the machine is shared: raw stepping again, after LoLA
    raw = (single + single_after) / 2
    rows = [
        ("raw env, single (`gym.make`, random actions), before LoLA", args.steps, single),
        ("raw env, batched (`gym.make_vec`, n=10, random actions)", args.steps // 10 * 10, batched),
        (f"LoLA (10 trajectories x {args.lookahead} steps per update, S-1-shaped model)", lola_steps, lola),
        ("raw env, single, after LoLA", args.steps, single_after),
    ]
    lines = [
        f"# HumEnv steps per second on `{id}`",
        "",
        f"- command: `python benchmarks/humenv_speed.py --task {args.task} --steps {args.steps} --lola-updates "
        f"{args.lola_updates} --lookahead {args.lookahead} --threads "
        f"{args.threads}{' --out ' + args.out if args.out else ''}`",
        f"- machine: {platform.processor() or platform.machine()}, torch {torch.__version__} with {torch.get_num_threads()} "
        "thread(s), "
        f"python {platform.python_version()}, {platform.system()} {platform.release()}",
        f"- BFM: Meta Motivo format, S-1 shapes (FB-CPR, simple networks, z_dim 256), random weights: {n_numbers:,} numbers",
        f"- date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M:%S} UTC",
        "",
        "| run | env steps timed | env steps/s |",
        "|---|---:|---:|",
        *(f"| {name} | {steps:,} | {rate:,.1f} |" for name, steps, rate in rows),
        "",
        f"- LoLA / raw single env (mean of the two raw runs): **{lola / raw:.2f}x** (target >= 0.5x: "
        f"{'met' if lola / raw >= 0.5 else 'not met'})",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)


if __name__ == "__main__":
    run_cli(main)
