"""
Env steps per second of LoLA, ReLA and TD3(I), next to raw env stepping, on one task and one BFM.

Usage::

    python benchmarks/fps.py [--env sb3_latent/pointmass_maze-reach_top_left-v0] [--bfm CHECKPOINT]
                             [--steps lola=60000 rela=1500 ...] [--threads 1] [--windows 3]
                             [--out benchmarks/results/fps.md]
    python benchmarks/fps.py --domains walker cheetah quadruped pointmass_maze [--out benchmarks/results/fps_domains.md]

The BFM is ``--bfm``, else the shipped ``sb3_latent/pretrained/pointmass_maze_fb/`` if present,
else an untrained ``FBModel(4, 2, FBConfig())`` (the cpu preset) with an inference buffer from
a few hold-explorer rollouts: speed does not depend on the weights. Each row runs a fixed number
of env steps after a short untimed warm-up (the first LoLA update, the first ReLA/TD3 updates),
so the rates are steady-state ones. The steps of a row are timed in ``--windows`` consecutive
windows and the row reports the median window's rate: on a shared machine one slow spell of
another process then moves a row less. Targets are those of issue 4.

With ``--domains``, only LoLA and raw single-env stepping are timed, on the first task of each
domain with its shipped model (an untrained cpu-preset FB of the domain's sizes where none is
shipped), and each LoLA row is divided by the raw row of the same task measured just before it.
"""

from __future__ import annotations

import argparse
import os
import platform
import shlex
import sys
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import sb3_latent  # noqa: F401  (registers the ids)
from sb3_latent import BFMLatentEnv, LoLA, ReLA
from sb3_latent.baselines import TD3Init
from sb3_latent.bfm import FBConfig, FBModel, InferenceBuffer, load_bfm
from sb3_latent.bfm.pretrained import PRETRAINED_DIR
from sb3_latent.cli import ArgumentParser, run_cli
from sb3_latent.data.explorers import HoldExplorer
from sb3_latent.envs import TASKS, env_id
from sb3_latent.envs.suite import parse_env_id

DEFAULT_ENV = "sb3_latent/pointmass_maze-reach_top_left-v0"
#: Env steps timed per row (about 5 minutes in all on one quiet CPU core here).
DEFAULT_STEPS = {
    "raw": 20_000,
    "vec": 50_000,
    "lola": 60_000,
    "rela": 2_000,
    "rela_uncached": 1_500,
    "rela_pd4": 2_500,
    "rela_2threads": 2_500,
    "rela_tf4_2threads": 2_500,
    "rela_medium": 2_500,
    "rela_medium_2threads": 3_000,
    "td3i": 600,
    "td3i_medium": 1_000,
}
#: Untimed warm-up steps per row.
WARMUP_STEPS = {key: 100 for key in DEFAULT_STEPS} | {"raw": 500, "vec": 1_000, "lola": 1_000}
LOLA_TARGET, LOLA_RAW_RATIO_TARGET, RELA_TARGET = 20_000, 0.5, 140


def hold_buffer(env_id: str, episodes: int = 3, seed: int = 0) -> InferenceBuffer:
    """An inference buffer from ``episodes`` hold-explorer rollouts."""
    env = gym.make(env_id)
    explorer = HoldExplorer(env, seed=seed)
    rows: dict[str, list] = {name: [] for name in InferenceBuffer.field_names()}
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        explorer.new_episode()
        done = False
        while not done:
            action = explorer.act(obs)
            next_obs, _, terminated, truncated, _ = env.step(action)
            for name, value in zip(rows, (obs, action, next_obs, env.unwrapped.get_state()), strict=True):
                rows[name].append(value)
            obs, done = next_obs, terminated or truncated
    return InferenceBuffer(
        **{name: np.asarray(v, dtype=np.float64 if name == "next_physics" else np.float32) for name, v in rows.items()}
    )


def resolve_bfm(path: str | None, env_id: str) -> tuple[FBModel, str]:
    """The BFM to time and a line describing it."""
    if path is None:
        domain = parse_env_id(env_id)[0]
        shipped = PRETRAINED_DIR / f"{domain}_fb"
        if (shipped / "config.json").is_file():
            return load_bfm(shipped), f"shipped model `{shipped.name}`"
    if path is not None:
        return load_bfm(path), f"checkpoint `{path}`"
    env = gym.make(env_id)
    torch.manual_seed(0)
    bfm = FBModel(
        env.observation_space.shape[0], env.action_space.shape[0], FBConfig(), domain=parse_env_id(env_id)[0], preset="cpu"
    )
    bfm.set_inference_buffer(hold_buffer(env_id))
    bfm.eval().requires_grad_(False)  # as a loaded checkpoint is
    sizes = f"{env.observation_space.shape[0]}, {env.action_space.shape[0]}"
    return (
        bfm,
        f"untrained `FBModel({sizes}, FBConfig())` (cpu preset; no shipped model found), hold-explorer inference buffer",
    )


def median_rate(run_window: Callable[[int], int], steps: int, windows: int) -> tuple[float, int]:
    """(median env steps/s over ``windows`` timed windows, env steps timed in all):
    ``run_window(n)`` takes about ``n`` env steps and returns how many it took."""
    rates, done = [], 0
    for _ in range(windows):
        start = time.perf_counter()
        n = run_window(max(1, steps // windows))
        rates.append(n / (time.perf_counter() - start))
        done += n
    return float(np.median(rates)), done


def raw_single(env_id: str, steps: int, warmup: int, windows: int) -> tuple[float, int]:
    """Env steps/s of one env (``gym.make``, wrappers included) under uniform random actions."""
    env = gym.make(env_id)
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def run(n: int) -> int:
        for action in rng.uniform(-1, 1, (n, *env.action_space.shape)).astype(np.float32):
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        return n

    run(warmup)
    return median_rate(run, steps, windows)


def raw_batched(env_id: str, steps: int, warmup: int, windows: int, num_envs: int = 10) -> tuple[float, int]:
    """Env steps/s (all copies) of ``gymnasium.make_vec(env_id, num_envs)`` under random actions."""
    envs = gym.make_vec(env_id, num_envs=num_envs)
    envs.reset(seed=0)
    rng = np.random.default_rng(0)

    def run(n: int) -> int:
        batches = max(1, n // num_envs)
        for action in rng.uniform(-1, 1, (batches, *envs.action_space.shape)).astype(np.float32):
            envs.step(action)
        return batches * num_envs

    run(warmup)
    rate = median_rate(run, steps, windows)
    envs.close()
    return rate


def timed_learn(model, steps: int, warmup: int, windows: int) -> tuple[float, int]:
    """(env steps/s, env steps) of ``model.learn`` after an untimed warm-up."""
    model.learn(warmup)

    def run(n: int) -> int:
        before = model.num_timesteps
        model.learn(n, reset_num_timesteps=False)
        return model.num_timesteps - before

    return median_rate(run, steps, windows)


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (
        f"{cpu}, {os.cpu_count()} logical CPUs, torch {torch.__version__} with {torch.get_num_threads()} thread(s), "
        f"python {platform.python_version()}, {platform.system()} {platform.release()}"
    )


def parse_steps(items: list[str]) -> dict[str, int]:
    steps = dict(DEFAULT_STEPS)
    for item in items:
        key, _, value = item.partition("=")
        if key not in steps or not value.isdigit():
            raise SystemExit(f"--steps expects KEY=N with KEY in {sorted(steps)}, got {item!r}")
        steps[key] = int(value)
    return steps


def domain_rows(
    domains: list[str], steps: dict[str, int], windows: int
) -> tuple[list[str], list[tuple[str, str, float, float]]]:
    """Raw single-env stepping and LoLA (defaults) on the first task of each domain, side by side.

    :return: the BFM line of each domain, and ``(domain, task id, raw rate, LoLA rate)`` rows
    """
    lines, rows = [], []
    for domain in domains:
        task_id = env_id(domain, TASKS[domain][0])
        bfm, bfm_line = resolve_bfm(None, task_id)
        raw, _ = raw_single(task_id, steps["raw"], WARMUP_STEPS["raw"], windows)
        lola = LoLA("BFMPolicy", BFMLatentEnv(task_id, bfm), seed=0)
        lola_rate, _ = timed_learn(lola, steps["lola"], WARMUP_STEPS["lola"], windows)
        print(f"{task_id}: raw {raw:,.0f}, LoLA {lola_rate:,.0f} env steps/s ({lola_rate / raw:.2f}x)", flush=True)
        lines.append(f"- {domain}: {bfm_line}")
        rows.append((domain, task_id, raw, lola_rate))
    return lines, rows


def main(argv: list[str] | None = None) -> str:
    parser = ArgumentParser(description=__doc__.split("\n\n")[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default=DEFAULT_ENV, help="task id")
    parser.add_argument(
        "--bfm", default=None, help="BFM checkpoint folder (default: the shipped model, else an untrained cpu-preset FB)"
    )
    parser.add_argument("--steps", nargs="*", default=[], metavar="KEY=N", help=f"env steps per row, defaults {DEFAULT_STEPS}")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--windows", type=int, default=3, help="timed windows per row (the row reports the median)")
    parser.add_argument("--domains", nargs="+", default=None, help="time only LoLA against raw stepping, per domain")
    parser.add_argument(
        "--out", default=None, help="markdown file to write (default benchmarks/results/fps.md, fps_domains.md with --domains)"
    )
    args = parser.parse_args(argv)
    if args.windows < 1:
        raise SystemExit(f"--windows must be at least 1, got {args.windows}")
    torch.set_num_threads(args.threads)
    steps = parse_steps(args.steps)
    if args.domains is not None:
        return write_domain_table(args, steps)
    bfm, bfm_line = resolve_bfm(args.bfm, args.env)

    rows: list[tuple[str, int, float, str]] = []
    rates: dict[str, float] = {}

    def row(name: str, n: int, rate: float, target: str = "", key: str = "") -> None:
        rows.append((name, n, rate, target))
        rates[key or name] = rate
        print(f"{name}: {rate:,.0f} env steps/s ({n} steps)", flush=True)

    raw, n = raw_single(args.env, steps["raw"], WARMUP_STEPS["raw"], args.windows)
    row("raw env, single (`gym.make`, random actions)", n, raw)
    vec, n = raw_batched(args.env, steps["vec"], WARMUP_STEPS["vec"], args.windows)
    row("raw env, batched (`gym.make_vec`, n=10, random actions)", n, vec)

    lola = LoLA("BFMPolicy", BFMLatentEnv(args.env, bfm), seed=0)
    lola_rate, n = timed_learn(lola, steps["lola"], WARMUP_STEPS["lola"], args.windows)
    row(
        f"LoLA (defaults: {lola.n_trajectories} trajectories x {lola.lookahead_horizon} steps per update)",
        n,
        lola_rate,
        f">= {LOLA_TARGET:,} and >= {LOLA_RAW_RATIO_TARGET}x raw single",
    )

    medium = ", fp32 matmuls in bf16 (`torch.set_float32_matmul_precision('medium')`)"
    # (key, label, algorithm, constructor arguments, fp32 matmul precision, torch threads or None for --threads)
    for key, name, algo, kwargs, precision, threads in (
        ("rela", "ReLA, UTD 1 (defaults: batch 256, policy_delay 1)", ReLA, {}, "highest", None),
        (
            "rela_uncached",
            "ReLA, UTD 1 (defaults), next-state parts recomputed at every update (`cache_next_state_parts=False`)",
            ReLA,
            {"replay_buffer_kwargs": {"cache_next_state_parts": False}},
            "highest",
            None,
        ),
        ("rela_pd4", "ReLA, UTD 1, policy_delay 4 (batch 256)", ReLA, {"policy_delay": 4}, "highest", None),
        ("rela_2threads", "ReLA, UTD 1 (defaults), 2 torch threads", ReLA, {}, "highest", 2),
        # The same UTD ratio, the updates run 4 at a time every 4 env steps (SB3's train_freq /
        # gradient_steps): 4 times fewer switches between collecting and training, each of which
        # starts on code and data the other has pushed out of the cache. Compared with
        # rela_2threads in the summary below.
        (
            "rela_tf4_2threads",
            "ReLA, UTD 1 as 4 updates every 4 env steps (`train_freq=4, gradient_steps=4`), 2 torch threads",
            ReLA,
            {"train_freq": 4, "gradient_steps": 4},
            "highest",
            2,
        ),
        ("rela_medium", "ReLA, UTD 1 (defaults)" + medium, ReLA, {}, "medium", None),
        ("rela_medium_2threads", "ReLA, UTD 1 (defaults)" + medium + ", 2 torch threads", ReLA, {}, "medium", 2),
        ("td3i", "TD3(I) (`TD3Init`, defaults: batch 256, 2x1024 critic)", TD3Init, {}, "highest", None),
        ("td3i_medium", "TD3(I) (defaults)" + medium, TD3Init, {}, "medium", None),
    ):
        torch.set_float32_matmul_precision(precision)
        torch.set_num_threads(threads or args.threads)
        rate, n = timed_learn(
            algo("BFMPolicy", args.env, bfm=bfm, seed=0, **kwargs), steps[key], WARMUP_STEPS[key], args.windows
        )
        row(
            name,
            n,
            rate,
            f">= {RELA_TARGET}" if key.startswith("rela") and key not in ("rela_pd4", "rela_uncached") else "",
            key=key,
        )
    torch.set_float32_matmul_precision("highest")
    torch.set_num_threads(args.threads)

    def verdict(ok: bool) -> str:
        return "met" if ok else "**not met**"

    ratio = lola_rate / raw
    rela_rows = {
        "fp32": "rela",
        "fp32, 2 threads": "rela_2threads",
        "fp32, 2 threads, 4 updates every 4 steps": "rela_tf4_2threads",
        "bf16 matmuls": "rela_medium",
        "bf16 matmuls, 2 threads": "rela_medium_2threads",
    }
    rela_rate = rates["rela"]
    cache_gain = rela_rate / rates["rela_uncached"]
    batched_gain = rates["rela_tf4_2threads"] / rates["rela_2threads"]
    lines = [
        f"# Env steps per second on `{args.env}`",
        "",
        f"- command: `{' '.join(shlex.quote(a) for a in [sys.executable.rsplit('/', 1)[-1], *sys.argv])}`",
        f"- machine: {machine()}",
        f"- BFM: {bfm_line}",
        f"- date: {time.strftime('%Y-%m-%d %H:%M:%S %Z')}",
        "",
        f"| run | env steps timed | env steps/s (median of {args.windows} windows) | target |",
        "|---|---:|---:|---|",
        *(f"| {name} | {n:,} | {rate:,.1f} | {target} |" for name, n, rate, target in rows),
        "",
        f"- LoLA / raw single env: **{ratio:.2f}x** "
        f"(target >= {LOLA_RAW_RATIO_TARGET}x: {verdict(ratio >= LOLA_RAW_RATIO_TARGET)})",
        f"- LoLA: {lola_rate:,.0f} steps/s (target >= {LOLA_TARGET:,}: {verdict(lola_rate >= LOLA_TARGET)})",
        f"- ReLA at UTD 1 (target >= {RELA_TARGET}): "
        + ", ".join(f"{label} {rates[key]:,.1f} ({verdict(rates[key] >= RELA_TARGET)})" for label, key in rela_rows.items()),
        f"- ReLA with / without the cached next-state parts (fp32, same run): **{cache_gain:.2f}x**",
        f"- ReLA with 4 updates every 4 env steps / one every step (UTD 1 both, 2 threads, same run): **{batched_gain:.2f}x**",
        "",
    ]
    return write_report(lines, Path(args.out or "benchmarks/results/fps.md"))


def write_report(lines: list[str], out: Path) -> str:
    """Write the report's lines to ``out``, print them, and return the text."""
    text = "\n".join(lines)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print("\n" + text)
    print(f"written to {out}")
    return text


def write_domain_table(args: argparse.Namespace, steps: dict[str, int]) -> str:
    """Run :func:`domain_rows` for ``args.domains`` and write its table."""
    unknown = [domain for domain in args.domains if domain not in TASKS]
    if unknown:
        raise SystemExit(f"--domains: unknown {unknown}; expected some of {sorted(TASKS)}")
    bfm_lines, rows = domain_rows(args.domains, steps, args.windows)
    lines = [
        "# LoLA env steps per second on each domain, next to raw single-env stepping",
        "",
        f"- command: `{' '.join(shlex.quote(a) for a in [sys.executable.rsplit('/', 1)[-1], *sys.argv])}`",
        f"- machine: {machine()}",
        f"- date: {time.strftime('%Y-%m-%d %H:%M:%S %Z')}",
        f"- steps timed per row: raw {steps['raw']:,}, LoLA {steps['lola']:,} (median of {args.windows} windows)",
        *bfm_lines,
        "",
        f"| task | raw single env (steps/s) | LoLA (steps/s) | LoLA / raw (target >= {LOLA_RAW_RATIO_TARGET}x) |",
        "|---|---:|---:|---:|",
        *(f"| `{task_id}` | {raw:,.0f} | {lola:,.0f} | **{lola / raw:.2f}x** |" for _, task_id, raw, lola in rows),
        "",
    ]
    return write_report(lines, Path(args.out or "benchmarks/results/fps_domains.md"))


if __name__ == "__main__":
    run_cli(main)
