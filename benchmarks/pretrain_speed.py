"""Pretraining speed: gradient updates per second of each BFM and preset on this machine.

    python benchmarks/pretrain_speed.py [--threads 2] [--seconds 10] [--models fb,hilp,psm]
    python benchmarks/pretrain_speed.py --profile [--threads 2]
    python benchmarks/pretrain_speed.py --reference PATH [--threads 2] [--seconds 10] [--repeats 3]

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

``--reference PATH`` instead times FB at the comparison config side by side with the public FB
implementation of Meta Motivo (``metamotivo.fb.agent.FBAgent``; not shipped, CC BY-NC: PATH is
the folder of a checkout that holds its ``metamotivo`` package) built at the same sizes (the
parameter counts of F, B and the actor are checked equal) and twin-head pessimism, and fed the
same random transitions. The two alternate window by window, so that a slow spell of the
machine falls on both; short windows and many pairs damp it further. It prints each one's
matmul FLOPs per update and median rate, and the per-pair ratios (ours / reference): median,
quartiles and range.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import itertools
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sb3_latent.bfm import OfflineReplay
from sb3_latent.bfm.fb import FBConfig
from sb3_latent.bfm.train import MODELS
from sb3_latent.cli import ArgumentParser, run_cli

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


def comparison_config() -> FBConfig:
    """FB at the fixed comparison config (F/actor 256 wide with towers of 128, B 256, batch 512, d = 100)."""
    return dataclasses.replace(
        MODELS["fb"][0].config_class.preset("cpu"),
        z_dim=100,
        hidden_dim=256,
        embedding_dim=128,
        backward_hidden_dim=256,
        batch_size=512,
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
    print(
        f"profiled: {total:.1f} ms per update, of which matmul kernels {matmul:.1f} ms ({flops / 1e9 / (matmul / 1e3):.0f} "
        "GFLOP/s in them)"
    )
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


def window_rate(update: Callable[[], object], seconds: float) -> float:
    """Calls of ``update`` per second over one window of ``seconds``."""
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        update()
        count += 1
    return count / (time.perf_counter() - start)


class _ReferenceReplay:
    """What ``FBAgent.update`` reads of a replay buffer (``buffer["train"].sample(n)``, a dict of
    tensors), drawn from our random transitions with our sampler."""

    def __init__(self, replay: OfflineReplay, generator: torch.Generator) -> None:
        self.replay, self.generator = replay, generator

    def __getitem__(self, key: str) -> _ReferenceReplay:
        if key != "train":
            raise KeyError(f"the reference asked for replay[{key!r}]: only 'train' is provided")
        return self

    def sample(self, n: int) -> dict[str, Any]:
        batch = self.replay.sample(n, self.generator)
        # terminated is [n, 1], as FBAgent reads it: its discount then scales row i of the [n, n] measure by transition i's.
        return {
            "observation": batch.obs,
            "action": batch.action,
            "next": {"observation": batch.next_obs, "terminated": batch.discount[:, None] == 0},
        }


def reference_agent(path: Path, config: FBConfig) -> Any:
    """Meta Motivo's ``FBAgent`` from the checkout at ``path``, with the sizes and losses of
    ``config`` (the comparison config): twin F heads, towers of hidden / 2, B with
    ``backward_layers`` hidden layers, the same twin-head pessimism (its penalty is on
    ``|head_1 - head_2|``, ours on half of it), no observation normaliser (ours has none), no
    compilation. One difference is left: its actor step evaluates F at a noisy action, ours at
    pi's own (same cost)."""
    if not (path / "metamotivo" / "fb" / "agent.py").is_file():
        raise SystemExit(
            f"--reference {path}: no metamotivo/fb/agent.py there (give the folder that holds the metamotivo package)"
        )
    if config.embedding_dim != config.hidden_dim // 2:
        raise SystemExit(
            f"--reference: the reference's towers are hidden / 2 = {config.hidden_dim // 2} wide, the config's "
            f"{config.embedding_dim}"
        )
    sys.path.insert(0, str(path))
    import metamotivo
    from metamotivo.fb.agent import FBAgent

    if not Path(metamotivo.__file__).resolve().is_relative_to(path.resolve()):
        raise SystemExit(f"--reference {path}: Python imports metamotivo from {metamotivo.__file__}, not from that folder")
    simple = {"hidden_dim": config.hidden_dim, "model": "simple", "hidden_layers": 1, "embedding_layers": 2}
    kwargs = {
        "model": {
            "obs_dim": OBS_DIM,
            "action_dim": ACTION_DIM,
            "device": "cpu",
            "norm_obs": False,
            "archi": {
                "z_dim": config.z_dim,
                "norm_z": True,
                "f": {**simple, "num_parallel": 2, "ensemble_mode": "batch"},
                "b": {"hidden_dim": config.backward_hidden_dim, "hidden_layers": config.backward_layers, "norm": True},
                "actor": simple,
            },
        },
        "train": {
            "batch_size": config.batch_size,
            "discount": config.discount,
            "fb_pessimism_penalty": config.target_pessimism / 2,
            "actor_pessimism_penalty": config.actor_pessimism / 2,
        },
        "compile": False,
        "cudagraphs": False,
    }
    # It prints a line per config field left at its default (and would print one for a misspelt
    # field): the checks below catch what such a typo would change.
    with contextlib.redirect_stdout(io.StringIO()):
        agent = FBAgent(**kwargs)
    train = agent.cfg.train
    taken = {
        "batch_size": train.batch_size,
        "discount": train.discount,
        "fb_pessimism_penalty": train.fb_pessimism_penalty,
        "actor_pessimism_penalty": train.actor_pessimism_penalty,
    }
    if taken != kwargs["train"] or not isinstance(agent._model._obs_normalizer, torch.nn.Identity):
        raise SystemExit(
            f"--reference: the agent did not take the settings asked for (asked {kwargs['train']} without a normaliser, got "
            f"{taken}, {agent._model._obs_normalizer})"
        )
    ours = MODELS["fb"][0](OBS_DIM, ACTION_DIM, config)
    for name, theirs in (
        ("forward_net", agent._model._forward_map),
        ("backward_net", agent._model._backward_map),
        ("actor", agent._model._actor),
    ):
        count, reference_count = (sum(p.numel() for p in module.parameters()) for module in (getattr(ours, name), theirs))
        if count != reference_count:
            raise SystemExit(
                f"--reference: {name} has {count} parameters here and {reference_count} in the reference: not the same "
                "architecture"
            )
    return agent


def compare_with_reference(path: Path, seconds: float, repeats: int) -> None:
    """Print FB's updates/s at the comparison config next to the reference's, timed in
    alternating windows, the per-pair ratios, and each one's matmul FLOPs per update."""
    from torch.utils.flop_counter import FlopCounterMode

    config = comparison_config()
    replay = random_replay()
    model_cls, trainer_cls = MODELS["fb"]
    trainer = trainer_cls(model_cls(OBS_DIM, ACTION_DIM, config), seed=0)
    agent = reference_agent(path, config)
    reference_replay = _ReferenceReplay(replay, torch.Generator().manual_seed(1))
    steps = itertools.count()

    def ours() -> None:
        trainer.update(replay.sample(config.batch_size, trainer.generator))

    def reference() -> None:
        agent.update(reference_replay, next(steps))

    flops = {}
    for name, update in (("ours", ours), ("reference", reference)):
        for _ in range(5):
            update()
        with FlopCounterMode(display=False) as counter:
            update()
        flops[name] = counter.get_total_flops() / 1e9
    pairs = [(window_rate(ours, seconds), window_rate(reference, seconds)) for _ in range(repeats)]
    ratios = sorted(a / b for a, b in pairs)
    print(
        f"comparison config: batch {config.batch_size}, hidden {config.hidden_dim}, towers {config.embedding_dim}, B "
        f"{config.backward_hidden_dim}, d = {config.z_dim}"
    )
    print("| implementation | matmul GFLOP per update | updates/s, median of the windows | range |")
    print("|---|---|---|---|")
    for label, name, rates in (
        ("sb3_latent FBTrainer", "ours", [a for a, _ in pairs]),
        (f"reference FBAgent ({Path(path).name})", "reference", [b for _, b in pairs]),
    ):
        print(f"| {label} | {flops[name]:.2f} | {statistics.median(rates):.1f} | {min(rates):.1f}-{max(rates):.1f} |")
    print(
        f"ours / reference over {repeats} pairs of {seconds:g} s windows: median {statistics.median(ratios):.2f}x, "
        f"quartiles {ratios[len(ratios) // 4]:.2f}-{ratios[(3 * len(ratios)) // 4]:.2f}, range "
        f"{ratios[0]:.2f}-{ratios[-1]:.2f}"
    )


def updates_per_second(
    model_name: str, config, seconds: float, compile: bool = False, precision: str = "fp32", warmup: int = 5, repeats: int = 1
) -> float:
    """Median over ``repeats`` windows of ``seconds`` of the updates per second of one trainer."""
    model_cls, trainer_cls = MODELS[model_name]
    replay = random_replay()
    trainer = trainer_cls(model_cls(OBS_DIM, ACTION_DIM, config), seed=0, compile=compile, precision=precision)
    for _ in range(warmup):
        trainer.update(replay.sample(config.batch_size, trainer.generator))
    rates = [
        window_rate(lambda: trainer.update(replay.sample(config.batch_size, trainer.generator)), seconds)
        for _ in range(repeats)
    ]
    return float(np.median(rates))


def main(argv: list[str] | None = None) -> None:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=10.0, help="timed seconds per window")
    parser.add_argument("--repeats", type=int, default=3, help="timed windows per row (the median is printed)")
    parser.add_argument("--models", default=",".join(MODELS))
    parser.add_argument("--skip-paper", action="store_true", help="leave out the (slow) paper presets")
    parser.add_argument(
        "--profile",
        action="store_true",
        help="take one FB update at the comparison config apart instead (uses --threads only)",
    )
    parser.add_argument(
        "--reference",
        type=Path,
        default=None,
        help="a checkout holding the metamotivo package: time its FBAgent beside ours instead",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, {args.threads} threads")
    if args.profile:
        profile_update()
        return
    if args.reference is not None:
        compare_with_reference(args.reference, args.seconds, args.repeats)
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
    run_cli(main)
