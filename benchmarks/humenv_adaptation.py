"""The paper's HumEnv protocol for a Meta Motivo model: zero-shot vs LoLA after 20 episodes
(6000 env steps, rollouts included), per task, with rliable aggregates. (Not ``humenv.py``:
run as a script, that name would shadow the humenv package.)

    python benchmarks/humenv_adaptation.py --bfm facebook/metamotivo-S-1 --buffer buffer_inference_500000.hdf5
    python benchmarks/humenv_adaptation.py --bfm <folder> --buffer <file> --tasks jump-2,headstand --seeds 5
    python benchmarks/humenv_adaptation.py --random-model --tasks move-ego-0-2,jump-2 --seeds 1   # plumbing only

``--bfm`` is a Meta Motivo folder (``config.json`` + ``model.safetensors``) or a Hub id;
``--buffer`` its inference buffer (Meta Motivo's HDF5, or sb3-latent's ``.safetensors``), of which
``--buffer-size`` rows are drawn to relabel each task's reward (Meta Motivo's evaluation draws
100,000). The model and those rows are written once as an sb3-latent BFM folder (``--prepared``),
then :mod:`benchmarks.adaptation` runs LoLA with ``zoo_hyperparams/lola.yml``'s HumEnv entry and
writes ``runs.csv`` and ``adaptation.md`` to ``--out``. ``--random-model`` uses a Meta Motivo
model of the S-1 shapes with random weights and a buffer of random-action steps instead: it
checks the pipeline, its numbers mean nothing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import adaptation  # noqa: E402  (the grid, its CSV and its report)

from sb3_latent.cli import ArgumentParser, run_cli


def random_buffer(task: str, steps: int, seed: int = 0):
    """``steps`` transitions of uniform random actions from HumEnv's Fall starts."""
    import gymnasium as gym

    from sb3_latent.bfm import InferenceBuffer
    from sb3_latent.envs import env_id

    env = gym.make(env_id("humenv", task), state_init="Fall")
    obs, _ = env.reset(seed=seed)
    rows: dict[str, list[np.ndarray]] = {name: [] for name in InferenceBuffer.field_names()}
    for action in np.random.default_rng(seed).uniform(-1, 1, (steps, 69)).astype(np.float32):
        next_obs, _, _, truncated, _ = env.step(action)
        for name, value in zip(rows, (obs, action, next_obs, env.unwrapped.get_state()), strict=False):
            rows[name].append(value)
        obs = env.reset()[0] if truncated else next_obs
    return InferenceBuffer(**{name: np.stack(value) for name, value in rows.items()})


def prepare(args: argparse.Namespace) -> Path:
    """The sb3-latent BFM folder of the model and the drawn buffer rows (written once)."""
    from sb3_latent.bfm import load_bfm, load_pretrained
    from sb3_latent.bfm.metamotivo import load_inference_buffer, random_metamotivo, s1_archi

    if (args.prepared / "config.json").is_file():
        print(f"using the prepared model in {args.prepared} (delete it to prepare again)")
        return args.prepared
    if args.random_model:
        model = random_metamotivo(358, 69, s1_archi(), seed=0)
        model.set_inference_buffer(random_buffer("move-ego-0-2", args.buffer_size))
    else:
        model = load_bfm(args.bfm) if Path(args.bfm).is_dir() else load_pretrained(args.bfm)
        if args.buffer is not None:
            model.set_inference_buffer(load_inference_buffer(args.buffer, size=args.buffer_size, seed=0))
        elif model.inference_buffer is None:
            raise SystemExit(
                f"--bfm {args.bfm} has no inference buffer: pass --buffer (e.g. data/buffer_inference_500000.hdf5 of the "
                "release)"
            )
        else:
            model.set_inference_buffer(model.inference_buffer.subsample(args.buffer_size))
    model.save(args.prepared)
    return args.prepared


def main(argv: list[str] | None = None) -> None:
    from sb3_latent.envs import humenv

    parser = ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--bfm", help="a Meta Motivo folder or Hub id (e.g. facebook/metamotivo-S-1)")
    source.add_argument("--random-model", action="store_true", help="an S-1-shaped model with random weights (pipeline check)")
    parser.add_argument(
        "--buffer", type=Path, default=None, help="the inference buffer (.hdf5 of the release, or .safetensors)"
    )
    parser.add_argument("--buffer-size", type=int, default=100_000, help="rows drawn from it for reward inference")
    parser.add_argument(
        "--tasks", default=",".join(humenv.STANDARD_TASKS), help="comma-separated HumEnv tasks (default: the 45)"
    )
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=20, help="LoLA's budget in episodes of 300 steps")
    parser.add_argument(
        "--eval-every", type=int, default=None, help="episodes between evaluations (default: zero-shot and the end)"
    )
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument(
        "--prepared", type=Path, default=Path("runs/humenv_bfm"), help="where the model with its buffer rows is written"
    )
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/humenv"))
    parser.add_argument("--ray", action="store_true", help="one Ray task per run")
    args = parser.parse_args(argv)
    if not humenv.available():
        raise SystemExit('humenv is not installed: pip install "humenv @ git+https://github.com/facebookresearch/humenv"')
    unknown = sorted(set(args.tasks.split(",")) - set(humenv.TASKS))
    if unknown:
        parser.error(f"--tasks: {unknown} are not HumEnv tasks; expected some of {humenv.TASKS}")
    prepared = prepare(args)
    grid = [
        "--domain",
        "humenv",
        "--bfm",
        str(prepared),
        "--algos",
        "lola",
        "--tasks",
        args.tasks,
        "--seeds",
        str(args.seeds),
        "--episodes",
        str(args.episodes),
        "--eval-every",
        str(args.eval_every or args.episodes),
        "--eval-episodes",
        str(args.eval_episodes),
        "--out",
        str(args.out),
        *(["--ray"] if args.ray else []),
    ]
    sys.argv = [sys.argv[0], *(argv if argv is not None else sys.argv[1:])]  # the command the report records
    adaptation.main(grid)


if __name__ == "__main__":
    run_cli(main)
