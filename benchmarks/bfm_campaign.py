"""The BFM campaign: continue the training of a domain's shipped model, then ship the
continuation if it is better.

    python benchmarks/bfm_campaign.py continue walker --add 150000
    python benchmarks/bfm_campaign.py select walker [--ship]

``continue`` regenerates the shipped model's RND data with the command its lineage records
(resumable: it collects only the missing episodes), then runs ``bfm.train --init-from`` the
shipped model into ``runs/campaign/<model>`` for ``--add`` more updates; run the same command
again to resume it after a kill. ``select`` scores the run's last checkpoint and the shipped
model, appends a row to ``benchmarks/results/pretraining/<model>/lineage.md`` and keeps the
run's zero-shot curve beside it; with ``--ship`` a continuation that wins is exported over the
shipped model.

Selection rule (fixed before any continuation ran): a continuation replaces the shipped model
iff its mean zero-shot return over the domain's four tasks, 20 episodes per task on env seeds
1000-1019, is higher than the shipped model's on the same seeds (never the report's seeds 0-49).
"""

from __future__ import annotations

import argparse
import csv
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np

from sb3_latent.bfm import load_bfm
from sb3_latent.bfm.pretrained import DEFAULT_PRETRAINED, PRETRAINED_DIR, export_model, load_pretrained
from sb3_latent.bfm.zero_shot import evaluate_latents, infer_task_z
from sb3_latent.data.exorl import buffer_dir
from sb3_latent.envs import TASKS, env_id

RESULTS = Path("benchmarks/results/pretraining")
SELECTION_SEED, SELECTION_EPISODES = 1000, 20
LINEAGE_HEADER = (
    "| run | updates before | updates after | training wall time | data command | score shipped | score continuation "
    "| shipped |\n|---|---:|---:|---:|---|---:|---:|---|\n"
)


def dataset_folder(data_command: str) -> Path:
    """The buffer folder that a recorded ``sb3_latent.data.collect`` command writes."""
    parser = argparse.ArgumentParser(add_help=False)
    for flag in ("--domain", "--explorer", "--out", "--name", "--start"):
        parser.add_argument(flag)
    args, _ = parser.parse_known_args(shlex.split(data_command)[3:])
    name = args.name or (f"{args.explorer}_{args.start}" if args.start else args.explorer)
    return buffer_dir(Path(args.out), args.domain, name)


def run_folder(name: str) -> Path:
    return Path("runs/campaign") / name


def continue_training(domain: str, add: int, seed: int) -> None:
    """Data by its recorded command, then ``bfm.train --init-from`` the shipped model (or ``--resume``)."""
    name = DEFAULT_PRETRAINED[domain]
    shipped = load_pretrained(name)
    if shipped.lineage is None:
        raise SystemExit(f"{name}: its config.json records no lineage (update count and data command)")
    data_command = shipped.lineage["runs"][-1]["data_command"]
    steps = shipped.lineage["updates"] + add
    train = shlex.split(f"python -m sb3_latent.bfm.train --model {shipped.kind} --preset {shipped.preset} --domain {domain}")
    train += ["--dataset", str(dataset_folder(data_command)), "--steps", str(steps), "--init-from", name, "--resume"]
    train += ["--data-command", data_command, "--threads", "1", "--eval-every", "10000", "--checkpoint-every", "5000"]
    train += ["--eval-episodes", "10", "--seed", str(seed), "--out", str(run_folder(name))]
    for command in (shlex.split(data_command), train):
        print("+", shlex.join(command), flush=True)
        subprocess.run([sys.executable, *command[1:]], check=True)


def selection_score(model, domain: str) -> tuple[float, dict[str, float]]:
    """Mean zero-shot return over the domain's tasks on the selection seeds, and each task's."""
    per_task = {}
    for task in TASKS[domain]:
        task_id = env_id(domain, task)
        returns = evaluate_latents(model, task_id, infer_task_z(model, task_id), SELECTION_EPISODES, seed=SELECTION_SEED)
        per_task[task] = float(np.mean(returns))
    return float(np.mean(list(per_task.values()))), per_task


def select(domain: str, ship: bool) -> None:
    """Score the run's checkpoint against the shipped model; a lineage row; ship a winner if asked."""
    name = DEFAULT_PRETRAINED[domain]
    run = run_folder(name)
    candidate = load_bfm(run / "checkpoint")
    shipped = load_pretrained(name)
    scores = {}
    for label, model in (("shipped", shipped), ("continuation", candidate)):
        scores[label], per_task = selection_score(model, domain)
        print(
            f"{label} ({model.lineage['updates']} updates): {scores[label]:.1f}", {k: round(v, 1) for k, v in per_task.items()}
        )
    wins = scores["continuation"] > scores["shipped"]
    out = RESULTS / name
    out.mkdir(parents=True, exist_ok=True)
    entry = candidate.lineage["runs"][-1]
    with (run / "zero_shot.csv").open() as f:
        rows = list(csv.reader(f))
    with (out / f"zero_shot_{entry['updates_before']}-{entry['updates_after']}.csv").open("w", newline="") as f:
        csv.writer(f).writerows(rows)
    lineage = out / "lineage.md"
    text = lineage.read_text() if lineage.is_file() else f"# {name}: continuations\n\n{LINEAGE_HEADER}"
    shipped_now = "yes" if wins and ship else ("no (lower score)" if not wins else "no (not asked)")
    text += (
        f"| {len(candidate.lineage['runs'])} | {entry['updates_before']} | {entry['updates_after']} | "
        f"{entry['wall_s'] / 3600:.1f} h | `{entry['data_command']}` | {scores['shipped']:.1f} | "
        f"{scores['continuation']:.1f} | {shipped_now} |\n"
    )
    lineage.write_text(text)
    print(f"{lineage}: {shipped_now}")
    if wins and ship:
        export_model(run / "checkpoint", PRETRAINED_DIR / name, overwrite=True)
        print(f"exported {run / 'checkpoint'} to {PRETRAINED_DIR / name}: refresh its model card's zero-shot table")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    cont = commands.add_parser("continue", help="data, then training from the shipped model (resumable)")
    cont.add_argument("domain", choices=sorted(DEFAULT_PRETRAINED))
    cont.add_argument("--add", type=int, default=150_000, help="updates to add to the shipped model's count")
    cont.add_argument("--seed", type=int, default=1, help="the trainer's seed (a continuation's own draws)")
    sel = commands.add_parser("select", help="score the run against the shipped model, a lineage.md row")
    sel.add_argument("domain", choices=sorted(DEFAULT_PRETRAINED))
    sel.add_argument("--ship", action="store_true", help="export a winning continuation over the shipped model")
    args = parser.parse_args(argv)
    if args.command == "continue":
        continue_training(args.domain, args.add, args.seed)
    else:
        select(args.domain, args.ship)


if __name__ == "__main__":
    main()
