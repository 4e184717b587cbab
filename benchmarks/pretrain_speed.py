"""Pretraining speed: gradient updates per second of each BFM and preset on this machine.

    python benchmarks/pretrain_speed.py [--threads 2] [--seconds 10] [--models fb,hilp,psm]
    python benchmarks/pretrain_speed.py --profile [--threads 2]

Rows: every model at its ``cpu`` and ``paper`` preset (pointmass dims: obs 4, action 2), and
FB at the fixed comparison config (F/actor hidden 256 with towers of 128, B 256, batch 512, d = 100),
whose target is >= 40 updates/s on 2 threads: eager, with ``--compile`` (torch.compile of
the losses; its compilation time is left out of the timing), under bf16 autocast, and with
``torch.set_float32_matmul_precision("medium")`` (fp32 matmuls computed in bf16 by oneDNN
on CPUs with AMX; ``--matmul-precision medium`` of the training CLI). Updates run on random
transitions: speed does not depend on the data. Each row is the median of ``--repeats``
timed windows, which damps the noise of a shared machine.

``--profile`` instead takes one FB update at the comparison config apart: its time, its
matmul FLOPs (``torch.utils.flop_counter``), the time of its matmul kernels and of the other
kernels (``torch.profiler``), and the GFLOP/s that this CPU's matmuls reach alone at the
update's shapes, i.e. how much of the update is matmul work and how close that work runs to
the machine's own matmul speed.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import time

import numpy as np
import torch

from sb3_latent.bfm import OfflineReplay
from sb3_latent.bfm.train import MODELS

OBS_DIM, ACTION_DIM = 4, 2


def random_replay(n: int = 100_000) -> OfflineReplay:
    """Random pointmass-sized transitions (speed does not depend on the data)."""
    rng = np.random.default_rng(0)
    return OfflineReplay(
        rng.uniform(-0.3, 0.3, (n, OBS_DIM)).astype(np.float32),
        rng.uniform(-1, 1, (n, ACTION_DIM)).astype(np.float32),
        rng.uniform(-0.3, 0.3, (n, OBS_DIM)).astype(np.float32),
        np.ones(n, np.float32),
    )


def comparison_config():
    """FB at the fixed comparison config (F/actor 256 wide with towers of 128, B 256, batch 512, d = 100)."""
    return dataclasses.replace(
        MODELS["fb"][0].config_class.preset("cpu"), z_dim=100, hidden_dim=256, embedding_dim=128, backward_hidden_dim=256, batch_size=512
    )


MATMUL_OPS = ("aten::mm", "aten::bmm", "aten::baddbmm", "aten::addmm")


def profile_update(updates: int = 30) -> None:
    """Print where one FB update at the comparison config spends its time (see the module docstring)."""
    from torch.profiler import ProfilerActivity, profile
    from torch.utils.flop_counter import FlopCounterMode

    model_cls, trainer_cls = MODELS["fb"]
    config = comparison_config()
    replay = random_replay()
    trainer = trainer_cls(model_cls(OBS_DIM, ACTION_DIM, config), seed=0)
    for _ in range(20):
        trainer.update(replay.sample(config.batch_size, trainer.generator))
    start = time.perf_counter()
    for _ in range(100):
        trainer.update(replay.sample(config.batch_size, trainer.generator))
    per_update = (time.perf_counter() - start) / 100
    with FlopCounterMode(display=False) as counter:
        trainer.update(replay.sample(config.batch_size, trainer.generator))
    flops = counter.get_total_flops()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(updates):
            trainer.update(replay.sample(config.batch_size, trainer.generator))
    events = prof.key_averages()
    matmul = sum(e.self_cpu_time_total for e in events if e.key in MATMUL_OPS) / updates / 1e3
    total = sum(e.self_cpu_time_total for e in events) / updates / 1e3
    print(f"one update: {per_update * 1e3:.1f} ms ({1 / per_update:.1f} updates/s), {flops / 1e9:.2f} GFLOP of matmuls")
    # The profiler's own overhead per kernel call inflates the total (and the small kernels' share) above the unprofiled time.
    print(f"profiled: {total:.1f} ms per update, of which matmul kernels {matmul:.1f} ms ({flops / 1e9 / (matmul / 1e3):.0f} GFLOP/s in them)")
    print("largest other kernels, ms per update:")
    others = sorted((e for e in events if e.key not in MATMUL_OPS), key=lambda e: -e.self_cpu_time_total)[:10]
    for event in others:
        print(f"  {event.key}: {event.self_cpu_time_total / updates / 1e3:.2f} ({event.count // updates} calls)")
    for m, k, n in ((512, 256, 256), (1024, 256, 256), (512, 512, 256), (2048, 2048, 2048)):
        a, b = torch.randn(m, k), torch.randn(k, n)
        for _ in range(5):
            a @ b
        reps = 10 if m >= 2048 else 200
        start = time.perf_counter()
        for _ in range(reps):
            a @ b
        print(f"a lone {m}x{k} @ {k}x{n} matmul: {2 * m * k * n * reps / (time.perf_counter() - start) / 1e9:.0f} GFLOP/s")


def updates_per_second(
    model_name: str, config, seconds: float, compile: bool = False, precision: str = "fp32", warmup: int = 5, repeats: int = 1
) -> float:
    """Median over ``repeats`` windows of ``seconds`` of the updates per second of one trainer."""
    model_cls, trainer_cls = MODELS[model_name]
    replay = random_replay()
    trainer = trainer_cls(model_cls(OBS_DIM, ACTION_DIM, config), seed=0, compile=compile, precision=precision)
    for _ in range(warmup):
        trainer.update(replay.sample(config.batch_size, trainer.generator))
    rates = []
    for _ in range(repeats):
        count, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            trainer.update(replay.sample(config.batch_size, trainer.generator))
            count += 1
        rates.append(count / (time.perf_counter() - start))
    return float(np.median(rates))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=10.0, help="timed seconds per window")
    parser.add_argument("--repeats", type=int, default=3, help="timed windows per row (the median is printed)")
    parser.add_argument("--models", default=",".join(MODELS))
    parser.add_argument("--skip-paper", action="store_true", help="leave out the (slow) paper presets")
    parser.add_argument("--profile", action="store_true", help="take one FB update at the comparison config apart instead (uses --threads only)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, {args.threads} threads")
    if args.profile:
        profile_update()
        return
    print("| model | config | batch | hidden | d | compiled | fp32 matmul precision | updates/s |")
    print("|---|---|---|---|---|---|---|---|")
    rows = []
    if "fb" in args.models.split(","):
        comparison = comparison_config()
        rows.append(("fb", "comparison (target >= 40/s)", comparison, False, "fp32", "highest"))
        rows.append(("fb", "comparison (target >= 40/s)", comparison, False, "fp32", "medium"))
        rows.append(("fb", "comparison (target >= 40/s)", comparison, True, "fp32", "highest"))
        rows.append(("fb", "comparison, bf16 autocast", comparison, False, "bf16", "highest"))
    for name in args.models.split(","):
        config_cls = MODELS[name][0].config_class
        presets = ("cpu",) if args.skip_paper else ("cpu", "paper")
        for preset in presets:
            config = config_cls.preset(preset, "pointmass_maze")
            rows.append((name, preset, config, False, "fp32", "highest"))
            if preset == "paper":
                rows.append((name, preset, config, False, "fp32", "medium"))
    for name, label, config, compile, precision, matmul_precision in rows:
        torch.set_float32_matmul_precision(matmul_precision)
        speed = updates_per_second(name, config, args.seconds, compile=compile, precision=precision, repeats=args.repeats)
        print(
            f"| {name} | {label} | {config.batch_size} | {config.hidden_dim} | {config.z_dim} | {'yes' if compile else 'no'} "
            f"| {matmul_precision} | {speed:.1f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
