"""
Paired speed comparison of two checkouts of this package, for a machine whose speed drifts.

Timings here move by 10-30% between runs (other tenants of the host), so two versions timed one
after the other can differ by more than the change being measured. This script runs both at
the same time, each pinned to its own core with one torch thread, and swaps the cores at every
repeat: whatever slows the machine slows both alike, and the ratio new / base of each pair is
what is reported (its median over the repeats).

Workloads:

- ``fb``: FB updates/s at issue 3's comparison config (batch 512, hidden 256, towers 128,
  B 256, d = 100, pointmass dims) on random transitions;
- ``rela``: ReLA's ``learn`` env steps/s at UTD 1 with its defaults on the shipped pointmass
  model, after 100 warm-up steps;
- ``lola``: LoLA's ``learn`` env steps/s with its defaults on the shipped pointmass model, after
  one warm-up update;
- ``lola_cheetah``: the same on cheetah run with the shipped cheetah model (the domain whose
  physics is cheapest, so where the per-step cost of the batched env shows most).

Usage::

    git worktree add /tmp/base HEAD~3     # the version to compare against
    python benchmarks/ab_compare.py --base /tmp/base --new . --workload rela --repeats 6
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

from sb3_latent.cli import ArgumentParser, run_cli

PROLOGUE = r"""
import sys, time, pathlib, torch
sys.path.insert(0, sys.argv[1])
import sb3_latent
checkout = pathlib.Path(sys.argv[1]).resolve()
assert pathlib.Path(sb3_latent.__file__).resolve().is_relative_to(checkout), f"imported {sb3_latent.__file__}, not {checkout}"
torch.set_num_threads(1)
"""


def lola_workload(latent_id: str, steps: int) -> str:
    """The workload timing LoLA's ``learn`` on ``latent_id`` with its defaults: ``steps`` env steps
    after 2500 warm-up steps."""
    return (
        PROLOGUE
        + f"""
from sb3_latent import LoLA
model = LoLA("BFMPolicy", "{latent_id}", seed=0)
model.learn(2500)
start = time.perf_counter()
model.learn({steps}, reset_num_timesteps=False)
print({steps} / (time.perf_counter() - start))
"""
    )


# The workloads run against any checkout, older ones included, so they spell out their configs
# (the fb one is pretrain_speed.py's comparison config) instead of importing them from a script.
WORKLOADS = {
    "fb": PROLOGUE
    + r"""
import dataclasses
import numpy as np
from sb3_latent.bfm import OfflineReplay
from sb3_latent.bfm.train import MODELS
model_cls, trainer_cls = MODELS["fb"]
config = dataclasses.replace(
    model_cls.config_class.preset("cpu"), z_dim=100, hidden_dim=256, embedding_dim=128, backward_hidden_dim=256, batch_size=512
)
rng, n = np.random.default_rng(0), 100_000
replay = OfflineReplay(rng.uniform(-0.3, 0.3, (n, 4)).astype(np.float32), rng.uniform(-1, 1, (n, 2)).astype(np.float32),
                       rng.uniform(-0.3, 0.3, (n, 4)).astype(np.float32), np.ones(n, np.float32))
trainer = trainer_cls(model_cls(4, 2, config), seed=0)
for _ in range(5):
    trainer.update(replay.sample(config.batch_size, trainer.generator))
start = time.perf_counter()
for _ in range(100):
    trainer.update(replay.sample(config.batch_size, trainer.generator))
print(100 / (time.perf_counter() - start))
""",
    "rela": PROLOGUE
    + r"""
from sb3_latent import ReLA
from sb3_latent.bfm import load_pretrained
model = ReLA("BFMPolicy", "sb3_latent/pointmass_maze-reach_top_left-v0", bfm=load_pretrained("pointmass_maze_fb"), seed=0)
model.learn(100)
start = time.perf_counter()
model.learn(1500, reset_num_timesteps=False)
print(1500 / (time.perf_counter() - start))
""",
    "lola": lola_workload("sb3_latent/pointmass_maze-reach_top_left-latent-v0", 50_000),
    "lola_cheetah": lola_workload("sb3_latent/cheetah-run-latent-v0", 30_000),
}


def run_pair(workload: str, base: Path, new: Path, cores: tuple[int, int]) -> dict[str, float]:
    """Both versions at once, ``base`` on ``cores[0]`` and ``new`` on ``cores[1]``; their rates."""
    procs = {
        name: subprocess.Popen(
            ["taskset", "-c", str(core), sys.executable, "-c", WORKLOADS[workload], str(path)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for name, path, core in (("base", base, cores[0]), ("new", new, cores[1]))
    }
    rates = {}
    for name, proc in procs.items():
        out, err = proc.communicate()
        if proc.returncode:
            raise SystemExit(f"the {name} checkout failed:\n{err[-2000:]}")
        rates[name] = float(out.strip().splitlines()[-1])
    return rates


def main(argv: list[str] | None = None) -> float:
    parser = ArgumentParser(description=__doc__.split("\n\n")[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--base", required=True, help="root of the checkout to compare against")
    parser.add_argument("--new", default=".", help="root of the checkout being measured")
    parser.add_argument("--workload", choices=sorted(WORKLOADS), required=True)
    parser.add_argument("--repeats", type=int, default=6, help="pairs to run (cores swapped at each)")
    args = parser.parse_args(argv)
    base, new = Path(args.base).resolve(), Path(args.new).resolve()
    for name, path in (("--base", base), ("--new", new)):
        if not (path / "sb3_latent" / "__init__.py").is_file():
            parser.error(f"{name} {path}: not a checkout of this package (no sb3_latent/__init__.py)")
    if args.repeats < 1:
        parser.error(f"--repeats={args.repeats}: expected >= 1")
    if shutil.which("taskset") is None:
        parser.error("taskset (util-linux) is needed to pin each version to its own core")
    if not {0, 1} <= os.sched_getaffinity(0):
        parser.error(
            f"the two versions run at once on cores 0 and 1; this process may only use cores {sorted(os.sched_getaffinity(0))}"
        )
    ratios = []
    for repeat in range(args.repeats):
        rates = run_pair(args.workload, base, new, (0, 1) if repeat % 2 == 0 else (1, 0))
        ratios.append(rates["new"] / rates["base"])
        print(
            f"pair {repeat + 1}: base {rates['base']:.1f}/s, new {rates['new']:.1f}/s, new/base {ratios[-1]:.3f}", flush=True
        )
    median = statistics.median(ratios)
    spread = f"min {min(ratios):.3f}, max {max(ratios):.3f}"
    print(f"{args.workload}: new/base median {median:.3f} over {args.repeats} pairs ({spread})")
    return median


if __name__ == "__main__":
    run_cli(main)
