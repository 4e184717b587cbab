"""Pretrain a BFM on a reward-free dataset.

Example (the shipped pointmass model's recipe is in ``sb3_latent/pretrained/pointmass_maze_fb/README.md``)::

    python -m sb3_latent.bfm.train --model fb --preset cpu --domain pointmass_maze \\
        --dataset data/point_mass_maze/hold_uniform/buffer --steps 100000 --out runs/fb_pointmass

The output folder gets ``checkpoint/`` (the exported model, loadable with
:func:`sb3_latent.bfm.load_bfm`, plus ``trainer.safetensors`` to resume), TensorBoard and CSV
logs of every loss under ``logs/``, and ``zero_shot.csv``, the zero-shot return on the
evaluation tasks along training. Run the same command with ``--resume`` to continue a killed
run from its last checkpoint (or a finished one to a larger ``--steps``): the earlier CSV log is
kept as ``logs/progress_until_<updates>.csv``, zero-shot rows logged after that checkpoint (which
the resumed run evaluates again) move to ``zero_shot_after_<updates>.csv``, and ``command.txt``
lists every command of the run. A resume must keep the run's ``--set`` values, ``--preset`` and
``--dataset`` (recorded in ``run.json``), and ask for more updates than the checkpoint has.

``--init-from RUN/checkpoint`` starts a new run (in another ``--out``) from a checkpoint's
weights and trainer state with changed training hyperparameters (``--set discount=0.998``,
learning rates, ...): a curriculum on a trained model, e.g. a longer horizon once value has
spread through nearby states. The update count goes on from the checkpoint's, so ``--steps``
is the total; a changed architecture field is refused. To continue such a run after a kill,
repeat its command with ``--resume``.

``--init-from walker_fb`` (a shipped model's name, or any exported model folder) continues the
training of an exported model, which holds no trainer state: its weights become the online,
target and averaged networks, its inference buffer and whitening come with them (so a
continuation of 0 updates, ``--steps`` equal to the model's update count, exports the same
model), and the optimisers and the random state start fresh. Every checkpoint records its
lineage in ``config.json``: the cumulative update count and, for each run that led to it, its
update range, its commands, its training wall time and the command that made its data
(``--data-command``).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import csv
import dataclasses
import fcntl
import json
import os
import shlex
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.logger import Logger, configure
from tqdm import tqdm

from sb3_latent.bfm.base import BaseBFM
from sb3_latent.bfm.buffer import OfflineReplay
from sb3_latent.bfm.checkpoint import (
    CONFIG_FILE,
    CheckpointError,
    InferenceBuffer,
    load_bfm,
    read_safetensors,
    recover_interrupted_save,
)
from sb3_latent.bfm.fb import FBModel, FBTrainer
from sb3_latent.bfm.hilp import HILPModel, HILPTrainer
from sb3_latent.bfm.pretrained import bfm_folder
from sb3_latent.bfm.psm import PSMModel, PSMTrainer
from sb3_latent.bfm.trainer import TRAINER_FILE, BaseTrainer, NonFiniteTrainingError
from sb3_latent.bfm.zero_shot import evaluate_latents, infer_task_z
from sb3_latent.cli import ArgumentParser, int_at_least, run_cli, unused_name
from sb3_latent.data.exorl import load_transitions
from sb3_latent.envs import TASKS, env_id

#: model name -> (frozen model class, trainer class)
MODELS: dict[str, tuple[type[BaseBFM], type[BaseTrainer]]] = {
    "fb": (FBModel, FBTrainer),
    "hilp": (HILPModel, HILPTrainer),
    "psm": (PSMModel, PSMTrainer),
}


def parse_overrides(config_cls: type, pairs: list[str]) -> dict[str, Any]:
    """``["discount=0.995", ...]`` -> typed overrides of the config dataclass's fields."""
    fields = {f.name: f for f in dataclasses.fields(config_cls)}
    overrides: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise ValueError(f"--set expects KEY=VALUE, got {pair!r}")
        if key not in fields:
            raise ValueError(f"--set {key}: {config_cls.__name__} has no field {key!r}; fields: {sorted(fields)}")
        default = fields[key].default
        if isinstance(default, bool):
            if value.lower() not in ("1", "true", "yes", "0", "false", "no"):
                raise ValueError(f"--set {key}={value}: expected true or false")
            overrides[key] = value.lower() in ("1", "true", "yes")
            continue
        try:
            overrides[key] = type(default)(value)
        except ValueError as error:
            raise ValueError(f"--set {key}={value}: {key} takes a {type(default).__name__} ({error})") from error
    return overrides


def build_parser() -> ArgumentParser:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", choices=sorted(MODELS), default="fb")
    parser.add_argument("--preset", choices=("cpu", "paper"), default="cpu")
    parser.add_argument("--domain", required=True, help="task domain of the data, e.g. pointmass_maze")
    parser.add_argument(
        "--dataset",
        required=True,
        nargs="+",
        help="ExoRL-format buffer folder(s) (the .../buffer folders of the episode files)",
    )
    parser.add_argument(
        "--steps", type=int_at_least(1), required=True, help="total gradient updates (a resumed run continues up to it)"
    )
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint")
    parser.add_argument(
        "--init-from",
        default=None,
        metavar="CHECKPOINT",
        help="start from another run's checkpoint (weights, targets, optimisers, random state, update count) with the --set "
        "changes, or continue an exported model (a folder or a shipped name, e.g. walker_fb: weights only, fresh "
        "optimisers); with --resume it is only read while OUT has no checkpoint yet",
    )
    parser.add_argument(
        "--data-command",
        default=None,
        metavar="COMMAND",
        help="the command that made --dataset, recorded in the checkpoints' lineage",
    )
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override a config field"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--compile", action="store_true", help="torch.compile the losses (faster after ~1 min of compiling)")
    parser.add_argument(
        "--precision", choices=("fp32", "bf16"), default="fp32", help="bf16: mixed-precision losses (autocast)"
    )
    parser.add_argument(
        "--matmul-precision",
        choices=("highest", "high", "medium"),
        default="highest",
        help="torch.set_float32_matmul_precision: 'medium' lets fp32 matmuls run in bf16 on CPUs with AMX (faster, less "
        "precise)",
    )
    parser.add_argument("--threads", type=int_at_least(0), default=0, help="torch CPU threads (0: torch's default)")
    parser.add_argument("--checkpoint-every", type=int_at_least(1), default=5000)
    parser.add_argument("--eval-every", type=int_at_least(1), default=5000)
    parser.add_argument("--eval-tasks", default="all", help="comma-separated task names of the domain, 'all' or 'none'")
    parser.add_argument("--eval-episodes", type=int_at_least(1), default=10)
    parser.add_argument("--log-every", type=int_at_least(1), default=500)
    parser.add_argument("--inference-buffer-size", type=int_at_least(1), default=50_000, help="rows kept for reward inference")
    parser.add_argument(
        "--max-episodes", type=int_at_least(1), default=None, help="read at most this many episodes per dataset folder"
    )
    return parser


def load_dataset(folders: list[str], max_episodes: int | None, domain: str | None = None):
    """The transitions of every folder, concatenated; folders whose widths disagree with each
    other, or with ``domain``'s env, are named."""
    parts = [load_transitions(folder, max_episodes=max_episodes) for folder in folders]
    if domain is not None:
        env = gym.make(env_id(domain, TASKS[domain][0]))
        expected = {
            "observation": env.observation_space.shape[0],
            "action": env.action_space.shape[0],
            "physics": env.unwrapped.state_size,
        }
        env.close()
    else:
        expected = {name: getattr(parts[0], name).shape[1] for name in ("observation", "action", "physics")}
    for folder, part in zip(folders, parts, strict=False):
        for name, width in expected.items():
            if getattr(part, name).shape[1] != width:
                label = name.replace("physics", "physics state")
                raise SystemExit(
                    f"--dataset {folder}: {label}s have {getattr(part, name).shape[1]} dims, expected {width}"
                    + (f" for domain {domain}" if domain else f" as in {folders[0]}")
                )
    return {field.name: np.concatenate([getattr(p, field.name) for p in parts]) for field in dataclasses.fields(parts[0])}


#: Bytes of training state per model parameter: the online, target and averaged weights, the
#: gradient and Adam's two moments, in float32.
TRAINING_BYTES_PER_PARAMETER = 6 * 4
#: Bytes of activations per batch row and network output (a bias entry): the online and target
#: passes and their gradients, in float32, with room for the losses' temporaries.
ACTIVATION_BYTES_PER_OUTPUT = 8 * 4


def _available_memory() -> int:
    """Bytes of memory this process can still take (``MemAvailable``; the physical memory where it is not reported)."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def _check_size(model_cls: type[BaseBFM], config: Any, replay: OfflineReplay) -> None:
    """Refuse a ``--set`` that cannot train here, before anything is allocated: a batch larger
    than the dataset, or sizes whose weights, optimiser state and batch activations (estimated
    from the networks built on PyTorch's meta device, which allocates nothing) exceed the memory
    available."""
    if config.batch_size > len(replay):
        raise SystemExit(f"--set batch_size={config.batch_size}: larger than the dataset's {len(replay)} transitions")
    with torch.device("meta"):
        named = list(model_cls(replay.obs_dim, replay.action_dim, config).named_parameters())
    parameters = sum(p.numel() for _, p in named)
    outputs = sum(p.numel() for name, p in named if name.endswith("bias"))
    needed = parameters * TRAINING_BYTES_PER_PARAMETER + config.batch_size * outputs * ACTIVATION_BYTES_PER_OUTPUT
    available = _available_memory()
    if needed > available:
        raise SystemExit(
            f"--set: these sizes (hidden_dim {getattr(config, 'hidden_dim', '?')}, z_dim {config.z_dim}, batch_size "
            f"{config.batch_size}) make {parameters:.3g} parameters and need about {needed / 2**30:.1f} GiB to train; "
            f"{available / 2**30:.1f} GiB are available"
        )


def _set_aside_rows_after(eval_file: Path, updates: int) -> None:
    """Move the zero-shot rows logged after ``updates`` (by a run killed before its next
    checkpoint, which this run repeats) from ``eval_file`` to ``zero_shot_after_<updates>.csv``,
    so the curve holds each update count once and no evaluation is lost."""
    if not eval_file.is_file():
        return
    with eval_file.open(newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    later = [row for row in body if int(row[0]) > updates]
    if not later:
        return
    with unused_name(eval_file.with_name(f"zero_shot_after_{updates}.csv")).open("w", newline="") as f:
        csv.writer(f).writerows([header, *later])
    kept = eval_file.with_name(eval_file.name + ".tmp")
    with kept.open("w", newline="") as f:
        csv.writer(f).writerows([header, *(row for row in body if int(row[0]) <= updates)])
    kept.replace(eval_file)  # atomic: a kill leaves the old file or the new one, never a truncated one


#: Config fields that shape the networks: ``--init-from`` cannot change them.
ARCHITECTURE_FIELDS = (
    "z_dim",
    "hidden_dim",
    "embedding_dim",
    "backward_hidden_dim",
    "backward_layers",
    "feature_hidden_dim",
    "feature_layers",
    "codebook_size",
    "basis_dim",
)


#: What a run folder records of its data, so that ``--resume`` goes on with the same.
RUN_FILE = "run.json"


def _restore(
    model_cls: type[BaseBFM],
    trainer_cls: type[BaseTrainer],
    checkpoint: Path,
    exported: BaseBFM,
    config: Any,
    args: argparse.Namespace,
    replay: OfflineReplay,
) -> tuple[BaseBFM, BaseTrainer]:
    """A model built with ``config`` and its trainer, in the state saved in ``checkpoint``, which
    must have fewer updates than ``--steps``."""
    if exported.obs_dim != replay.obs_dim or exported.action_dim != replay.action_dim:
        raise SystemExit(f"{checkpoint}: obs/action dims {exported.obs_dim}/{exported.action_dim} do not match the dataset's")
    model = model_cls(exported.obs_dim, exported.action_dim, config, domain=args.domain, preset=exported.preset).to(
        args.device
    )
    trainer = trainer_cls(model, seed=args.seed, compile=args.compile, precision=args.precision)
    try:
        trainer.load_state_tensors(
            read_safetensors(checkpoint / TRAINER_FILE, torch_tensors=True), source=str(checkpoint / TRAINER_FILE)
        )
    except (CheckpointError, ValueError) as error:
        raise SystemExit(str(error)) from error
    if args.steps <= trainer.num_updates:  # a resume or a fork that would train nothing
        raise SystemExit(
            f"--steps {args.steps} is the total update count, and {checkpoint} already has {trainer.num_updates}: ask for more"
        )
    return model, trainer


def _continue(
    model_cls: type[BaseBFM],
    trainer_cls: type[BaseTrainer],
    source: Path,
    exported: BaseBFM,
    config: Any,
    args: argparse.Namespace,
    replay: OfflineReplay,
) -> tuple[BaseBFM, BaseTrainer]:
    """A model built with ``config`` holding the exported model's weights and buffers, and a
    fresh trainer for it (targets and weight average copied from those weights, new optimisers)
    whose update count goes on from the export's lineage."""
    if exported.obs_dim != replay.obs_dim or exported.action_dim != replay.action_dim:
        raise SystemExit(f"{source}: obs/action dims {exported.obs_dim}/{exported.action_dim} do not match the dataset's")
    model = model_cls(exported.obs_dim, exported.action_dim, config, domain=args.domain, preset=exported.preset)
    model.load_state_dict(exported.state_dict())
    model = model.to(args.device)
    trainer = trainer_cls(model, seed=args.seed, compile=args.compile, precision=args.precision)
    if exported.lineage is None:
        tqdm.write(f"--init-from {source}: its config.json records no update count; counting from 0")
    trainer.num_updates = trainer.loaded_from_export_at = exported.lineage["updates"] if exported.lineage else 0
    if args.steps < trainer.num_updates:
        raise SystemExit(f"--steps {args.steps} is the total update count, and {source} already has {trainer.num_updates}")
    tqdm.write(
        f"continuing {source} from {trainer.num_updates} updates: weights, target and averaged networks from the export; "
        "the optimisers and the random state start fresh"
    )
    return model, trainer


def _lineage(
    previous: dict[str, Any] | None, updates: int, command: str, data_command: str | None, init_from: str | None
) -> dict[str, Any]:
    """The lineage a run's checkpoints record (:attr:`~sb3_latent.bfm.base.BaseBFM.lineage`): a
    resume (``previous`` given, ``init_from`` ``None``) adds its command to the last run; a
    fork or continuation adds a run starting at ``updates``; a new run starts the record."""
    if previous is not None and init_from is None:
        lineage = copy.deepcopy(previous)
        lineage["runs"][-1]["commands"].append(command)
        return lineage
    runs = copy.deepcopy(previous["runs"]) if previous is not None else []
    runs.append(
        {
            "updates_before": updates,
            "updates_after": updates,
            "commands": [command],
            "data_command": data_command,
            "init_from": init_from,
            "wall_s": 0.0,
        }
    )
    return {"updates": updates, "runs": runs}


#: How a run starts: from scratch; from OUT's checkpoint (``--resume``); from another run's
#: checkpoint, weights and trainer state (``--init-from RUN/checkpoint``, a fork); or from an
#: exported model, weights only (``--init-from MODEL``, a continuation).
StartKind = Literal["fresh", "resume", "fork", "continuation"]

#: The zero-shot returns along training, one row per evaluation and task.
ZERO_SHOT_FILE = "zero_shot.csv"


@dataclasses.dataclass(frozen=True)
class RunPlan:
    """Where a run writes and what it starts from, as :func:`_plan_run` found them.

    :param out: the run folder, ``--out``.
    :param checkpoint: its checkpoint folder, ``OUT/checkpoint``.
    :param init_from: the folder ``--init-from`` names, where the run starts from it (``None``
        otherwise, as for a ``--resume`` once OUT has a checkpoint).
    :param kind: how the run starts.
    """

    out: Path
    checkpoint: Path
    init_from: Path | None
    kind: StartKind


def _set_up_torch(args: argparse.Namespace) -> None:
    """Refuse an unusable ``--device`` before anything is read (a paper-sized dataset takes
    minutes to load), then set the threads, the matmul precision and the seed."""
    try:
        torch.empty(0, device=args.device)
    except (RuntimeError, AssertionError) as error:
        raise SystemExit(f"--device {args.device!r} is not usable here ({error})") from error
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.set_float32_matmul_precision(args.matmul_precision)
    torch.manual_seed(args.seed)


def _plan_run(args: argparse.Namespace) -> RunPlan:
    """Check ``--out``, ``--resume`` and ``--init-from`` against what the folders hold (after
    putting back a checkpoint whose save was killed) and tell how the run starts."""
    out = Path(args.out)
    checkpoint = out / "checkpoint"
    recover_interrupted_save(checkpoint)
    if checkpoint.exists() and not args.resume:
        raise SystemExit(f"{checkpoint} exists: pass --resume to continue that run, or choose another --out")
    if args.init_from and Path(args.init_from).resolve() == checkpoint.resolve():
        raise SystemExit(
            f"--init-from {args.init_from} is OUT's own checkpoint: --resume alone continues it; give a fork another --out"
        )
    # --resume wins once OUT has a checkpoint, so an --init-from run resumes with its own command plus --resume.
    init_from = bfm_folder(args.init_from) if args.init_from and not (args.resume and checkpoint.exists()) else None
    # An exported model (no trainer state) is continued from its weights; a run's checkpoint is forked.
    continuation = init_from is not None and not (init_from / TRAINER_FILE).is_file()
    if continuation and ((init_from / "checkpoint" / TRAINER_FILE).is_file() or not (init_from / CONFIG_FILE).is_file()):
        if (init_from / "checkpoint" / TRAINER_FILE).is_file():
            what = f"is a run folder, not its checkpoint: pass {init_from / 'checkpoint'}"
        elif init_from.exists():
            what = "holds no model (no config.json): give a run's checkpoint folder, an exported model or a shipped name"
        else:
            what = "does not exist; give a run's checkpoint folder (RUN/checkpoint), an exported model or a shipped name"
        raise SystemExit(f"--init-from: {init_from} {what}")
    # The run writes command.txt and config.json into OUT: never into a model's own folder.
    if (out / "model.safetensors").exists() or (
        init_from is not None and init_from.resolve() in (out.resolve(), *out.resolve().parents)
    ):
        raise SystemExit(f"--out {out} is a model's checkpoint folder (or inside one): choose a new folder for the run")
    if init_from is None and args.resume and not (checkpoint / TRAINER_FILE).is_file():
        what = "has no trainer state (an exported model cannot be resumed)" if checkpoint.exists() else "does not exist"
        raise SystemExit(f"--resume: {checkpoint} {what}; check --out, or start a new run without --resume")
    if init_from is not None:
        kind: StartKind = "continuation" if continuation else "fork"
    else:
        kind = "resume" if args.resume else "fresh"
    return RunPlan(out, checkpoint, init_from, kind)


def _eval_tasks(args: argparse.Namespace) -> list[str]:
    """The tasks of ``--eval-tasks``, checked to be tasks of ``--domain``."""
    if args.domain not in TASKS:
        raise SystemExit(f"--domain {args.domain!r}: expected one of {sorted(TASKS)}")
    tasks = (
        list(TASKS[args.domain])
        if args.eval_tasks == "all"
        else []
        if args.eval_tasks == "none"
        else args.eval_tasks.split(",")
    )
    unknown = [t for t in tasks if t not in TASKS[args.domain]]
    if unknown:
        raise SystemExit(f"--eval-tasks: {unknown} are not tasks of {args.domain}; expected some of {TASKS[args.domain]}")
    return tasks


def _config_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The ``--set`` values, typed, each checked in its field's domain (discount in (0, 1), sizes
    >= 1, ...) on the ``--preset`` config, before the data is read."""
    config_class = MODELS[args.model][0].config_class
    try:
        overrides = parse_overrides(config_class, args.overrides)
    except ValueError as error:
        raise SystemExit(str(error)) from error
    try:
        config_class.preset(args.preset, args.domain, **overrides)
    except ValueError as error:
        raise SystemExit(f"--set: {error}") from error
    return overrides


def _read_data(args: argparse.Namespace) -> tuple[OfflineReplay, InferenceBuffer]:
    """The ``--dataset`` transitions as the replay the run samples, and the ``--inference-buffer-size``
    of them (drawn with ``--seed``) that a new model keeps for reward inference."""
    data = load_dataset(args.dataset, args.max_episodes, args.domain)
    replay = OfflineReplay(
        data["observation"],
        data["action"],
        data["next_observation"],
        data["discount"],
        device=args.device,
        steps_left=data["steps_left"],
    )
    buffer = InferenceBuffer(
        observation=data["observation"],
        action=data["action"],
        next_observation=data["next_observation"],
        next_physics=data["next_physics"],
    ).subsample(args.inference_buffer_size, seed=args.seed)
    return replay, buffer


def _resumed_checkpoint(args: argparse.Namespace, plan: RunPlan, overrides: dict[str, Any], datasets: list[str]) -> BaseBFM:
    """OUT's checkpoint, which ``--resume`` goes on from; refused unless the command keeps its
    ``--set`` values, the run's ``--dataset`` (recorded in ``run.json``) and its ``--preset``."""
    exported = load_bfm(plan.checkpoint, expected_kind=MODELS[args.model][0].kind)
    # "The same command with --resume" is the way to resume: its --set must agree with the
    # checkpoint's config, which the resumed run keeps.
    changed = {k: v for k, v in overrides.items() if getattr(exported.config, k) != v}
    if changed:
        was = {k: getattr(exported.config, k) for k in changed}
        raise SystemExit(f"--resume keeps the checkpoint's config: --set {changed} differs from {plan.checkpoint}'s {was}")
    run_file = plan.out / RUN_FILE
    recorded = json.loads(run_file.read_text())["dataset"] if run_file.is_file() else datasets
    if recorded != datasets:
        raise SystemExit(f"--resume keeps the run's data: --dataset {datasets} differs from {recorded} ({run_file})")
    if exported.preset is not None and exported.preset != args.preset:
        raise SystemExit(
            f"--resume keeps the checkpoint's config: --preset {args.preset} differs from {plan.checkpoint}'s "
            f"{exported.preset!r}"
        )
    return exported


def _init_from_model(args: argparse.Namespace, init_from: Path, overrides: dict[str, Any]) -> tuple[BaseBFM, Any]:
    """The model ``--init-from`` names, and the config the run trains it with (its own with the
    ``--set`` changes); refused if it is of another domain or the changes touch its architecture."""
    try:
        exported = load_bfm(init_from, expected_kind=MODELS[args.model][0].kind)
    except CheckpointError as error:
        raise SystemExit(f"--init-from: {error}") from error
    if exported.domain is not None and exported.domain != args.domain:
        raise SystemExit(f"--init-from {init_from}: a model of domain {exported.domain!r}; --domain is {args.domain!r}")
    config = dataclasses.replace(exported.config, **overrides)
    changed = {
        name: (getattr(exported.config, name), getattr(config, name))
        for name in ARCHITECTURE_FIELDS
        if hasattr(config, name) and getattr(exported.config, name) != getattr(config, name)
    }
    if changed:
        raise SystemExit(
            f"--init-from {init_from}: --set may change training hyperparameters, not the architecture: {changed} (was, asked)"
        )
    return exported, config


def _start(
    args: argparse.Namespace, plan: RunPlan, overrides: dict[str, Any], replay: OfflineReplay, datasets: list[str]
) -> tuple[BaseBFM, BaseTrainer, BaseBFM | None]:
    """The model the run trains and its trainer, as :data:`StartKind` says, and the checkpoint or
    exported model they go on from (``None`` for a fresh run)."""
    model_cls, trainer_cls = MODELS[args.model]
    if plan.kind == "fresh":
        config = model_cls.config_class.preset(args.preset, args.domain, **overrides)
        _check_size(model_cls, config, replay)
        model = model_cls(replay.obs_dim, replay.action_dim, config, domain=args.domain, preset=args.preset).to(args.device)
        return model, trainer_cls(model, seed=args.seed, compile=args.compile, precision=args.precision), None
    if plan.kind == "resume":
        exported = _resumed_checkpoint(args, plan, overrides, datasets)
        return (*_restore(model_cls, trainer_cls, plan.checkpoint, exported, exported.config, args, replay), exported)
    exported, config = _init_from_model(args, plan.init_from, overrides)
    if plan.kind == "continuation":
        return (*_continue(model_cls, trainer_cls, plan.init_from, exported, config, args, replay), exported)
    if (exported.config.weight_ema > 0) != (config.weight_ema > 0):
        # The weight average is part of the saved trainer state: it can change its decay, not appear or vanish.
        raise SystemExit(
            f"--init-from {plan.init_from}: weight_ema {exported.config.weight_ema} -> {config.weight_ema} turns the weight "
            "average on or off; keep it > 0 or 0"
        )
    return (*_restore(model_cls, trainer_cls, plan.init_from, exported, config, args, replay), exported)


def _write_run_folder(plan: RunPlan, command: str, config: Any, updates: int, datasets: list[str]) -> None:
    """Write what OUT records of a run that starts at ``updates`` with the model config
    ``config``: ``command.txt`` (after the commands an interrupted or resumed run left there, and
    a line on how this one starts), ``config.json`` and ``run.json`` (its data). The CSV log of an
    earlier attempt (SB3's CSV writer truncates the file it opens) is moved aside under this run's
    first update, and the zero-shot rows after it (which this run evaluates again) too."""
    plan.out.mkdir(parents=True, exist_ok=True)
    earlier = (plan.out / "command.txt").read_text() if (plan.out / "command.txt").is_file() else ""
    if plan.init_from is not None:
        earlier += f"# initialised from {plan.init_from} at {updates} updates, config {dataclasses.asdict(config)}:\n"
    elif updates:
        earlier = (earlier or "# (no command.txt was found)\n") + f"# resumed at {updates} updates:\n"
    elif earlier:
        earlier += "# restarted from scratch (no checkpoint was left):\n"
    previous_log = plan.out / "logs" / "progress.csv"
    if previous_log.exists():
        previous_log.rename(unused_name(previous_log.with_name(f"progress_until_{updates}.csv")))
    _set_aside_rows_after(plan.out / ZERO_SHOT_FILE, updates)
    (plan.out / "command.txt").write_text(earlier + command + "\n")
    (plan.out / "config.json").write_text(json.dumps(dataclasses.asdict(config), indent=2))
    (plan.out / RUN_FILE).write_text(json.dumps({"dataset": datasets}, indent=2))


def _evaluate(args: argparse.Namespace, trainer: BaseTrainer, tasks: list[str], logger: Logger, eval_file: Path) -> None:
    """Log the zero-shot return of the model as trained so far on each of ``tasks``
    (``--eval-episodes`` episodes) and append it to ``eval_file``, one row per task."""
    exported = trainer.export_model()
    rows = []
    for task in tasks:
        task_id = env_id(args.domain, task)
        returns = evaluate_latents(exported, task_id, infer_task_z(exported, task_id), args.eval_episodes, seed=args.seed)
        logger.record(f"zero_shot/{task}", float(returns.mean()))
        rows.append([trainer.num_updates, task, float(returns.mean()), float(returns.std())])
    new_file = not eval_file.exists()
    with eval_file.open("a", newline="") as f:
        writer = csv.writer(f)
        if new_file:
            writer.writerow(["updates", "task", "return_mean", "return_std"])
        writer.writerows(rows)


def _train(
    args: argparse.Namespace,
    plan: RunPlan,
    trainer: BaseTrainer,
    replay: OfflineReplay,
    tasks: list[str],
    lineage: dict[str, Any],
) -> None:
    """The training loop, up to ``--steps`` updates: the losses logged every ``--log-every``,
    the zero-shot returns every ``--eval-every``, a checkpoint (with ``lineage`` and the trainer
    state) every ``--checkpoint-every`` and at the end. A run that starts at ``--steps`` (a
    continuation of 0 updates) saves the model it starts from, with its lineage."""
    logger = configure(str(plan.out / "logs"), ["csv", "tensorboard"])
    wall_before, start = lineage["runs"][-1].get("wall_s", 0.0), time.time()

    def save() -> None:
        lineage["updates"] = lineage["runs"][-1]["updates_after"] = trainer.num_updates
        lineage["runs"][-1]["wall_s"] = round(wall_before + time.time() - start, 1)
        exported = trainer.export_model()
        exported.lineage = lineage
        exported.save(plan.checkpoint, extra_files={TRAINER_FILE: trainer.state_tensors()})

    if trainer.num_updates == args.steps:
        save()
    with tqdm(total=args.steps, initial=trainer.num_updates, desc=f"{args.model} pretraining", unit="upd") as bar:
        while trainer.num_updates < args.steps:
            try:
                losses = trainer.update(trainer.sample(replay))
            except NonFiniteTrainingError as error:
                kept = f"{plan.checkpoint} keeps the last good one" if plan.checkpoint.exists() else "no checkpoint written"
                raise SystemExit(f"{error}; {kept}") from error
            if not losses:  # skipped: a non-finite loss or gradient (counted by the trainer)
                continue
            bar.update(1)
            step = trainer.num_updates
            if step % args.log_every == 0:
                for key, value in losses.items():
                    logger.record(f"train/{key}", value)
                logger.record("train/nonfinite_skipped_steps", sum(trainer.nonfinite_steps.values()))
                logger.record("time/updates_per_s", bar.format_dict["rate"] or 0.0)
            if tasks and step % args.eval_every == 0:
                _evaluate(args, trainer, tasks, logger, plan.out / ZERO_SHOT_FILE)
            if step % args.checkpoint_every == 0 or step == args.steps:
                save()
            if step % args.log_every == 0 or step % args.eval_every == 0:
                logger.record("time/updates", step)
                logger.dump(step)
    tqdm.write(f"done: {trainer.num_updates} updates in {time.time() - start:.0f} s; model at {plan.checkpoint}")


def run(args: argparse.Namespace, argv: list[str]) -> Path:
    """Train as ``args`` says; ``argv`` (the arguments ``args`` was parsed from) goes into ``command.txt``.

    Every argument is checked before the data is read, and the data before the run folder is
    written; the run then trains (:func:`_train`).

    :return: the run's checkpoint folder.
    """
    _set_up_torch(args)
    plan = _plan_run(args)
    tasks = _eval_tasks(args)
    overrides = _config_overrides(args)
    replay, buffer = _read_data(args)
    datasets = [str(Path(folder).resolve()) for folder in args.dataset]
    model, trainer, exported = _start(args, plan, overrides, replay, datasets)
    # A resumed run or a continuation keeps the inference buffer (and so the z_r) of the model it goes on from.
    kept_buffer = exported.inference_buffer if plan.kind in ("resume", "continuation") else None
    model.set_inference_buffer(kept_buffer if kept_buffer is not None else buffer)
    command = "python -m sb3_latent.bfm.train " + shlex.join(argv)
    lineage = _lineage(
        None if exported is None else exported.lineage,
        trainer.num_updates,
        command,
        args.data_command,
        None if plan.init_from is None else args.init_from,
    )
    _write_run_folder(plan, command, model.config, trainer.num_updates, datasets)
    _train(args, plan, trainer, replay, tasks, lineage)
    return plan.checkpoint


@contextlib.contextmanager
def run_folder_lock(out: Path) -> Iterator[None]:
    """Hold an exclusive lock on the run folder ``out`` (created if new) while a run writes it:
    a second ``bfm.train`` on the same ``--out`` is refused, since its start would clean up the
    temporary folder of the first one's checkpoint save. The lock goes with the process; a
    folder it created is removed again if the run wrote nothing (it was refused)."""
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    folder = os.open(out, os.O_RDONLY)
    try:
        try:
            fcntl.flock(folder, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SystemExit(
                f"--out {out}: another bfm.train is writing this run folder (it holds its lock): wait for it to end, "
                "or choose another --out"
            ) from None
        yield
    finally:
        os.close(folder)
        if created and not any(out.iterdir()):
            out.rmdir()


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    with run_folder_lock(Path(args.out)):
        run(args, argv)


if __name__ == "__main__":
    run_cli(main)
