"""The paper's adaptation protocol (Section 4) as a resumable, optionally Ray-distributed grid.

    python benchmarks/adaptation.py --preset cpu --algos lola,rela,td3_init,td3_warm_start
    python benchmarks/adaptation.py --preset cpu --ray                   # local Ray
    python benchmarks/adaptation.py --preset cpu --ray --address auto    # an existing cluster
    python benchmarks/adaptation.py --gym-packages my_rewards --tasks my_task   # tasks of register_task

For each (BFM, task, algorithm, seed): evaluate the zero-shot policy, adapt for ``episodes``
episodes of env interaction (an episode is 1000 env steps, 300 on HumEnv; LoLA's lookahead rollouts count), and
every ``eval_every`` episodes evaluate the deterministic policy over ``eval_episodes``
episodes. Each evaluation is one row of ``<out>/runs.csv`` (return, improvement over zero-shot
in %, cosine of z to z_r where the algorithm has a latent). Finished runs are skipped when
the grid restarts, and a run that raises is listed at the end without stopping the others.
Two commands may share one ``--out`` (each finished run is saved under the folder's lock), but
each runs its own list: give them different runs. The aggregate (rliable IQM with 95% bootstrap
intervals over tasks x seeds), a markdown table and the plots land next to the CSV
(``benchmarks/adaptation_report.py``, which also summarises several grids by domain).

Algorithms are built from ``zoo_hyperparams/<algo>.yml`` (the env's entry, else
``default``), the same files as ``python -m sb3_latent.train``. ``--gym-packages`` names modules that
register tasks (:func:`sb3_latent.envs.register_task`), imported by the driver and by every run, as
rl-zoo3's flag of that name.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import fcntl
import importlib
import math
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from adaptation_report import FIELDS, write_report

from sb3_latent.cli import ArgumentParser, run_cli

PRESETS = {
    # Sized so that LoLA over the 7 pointmass tasks x 3 seeds runs in well under an hour here.
    "cpu": {"episodes": 20, "eval_every": 2, "eval_episodes": 10, "seeds": 3},
    "paper": {"episodes": 300, "eval_every": 10, "eval_episodes": 50, "seeds": 5},
}
EPISODE_STEPS = 1000


def episode_steps(task: str) -> int:
    """Env steps of one episode of the task env ``task`` (1000 for DMC, 300 for HumEnv)."""
    from sb3_latent.envs import humenv

    return humenv.EPISODE_STEPS if task.startswith(f"sb3_latent/{humenv.DOMAIN}-") else EPISODE_STEPS


def searches_latents(model) -> bool:
    """Whether the model's policy is pi_z of the frozen BFM for one adapted z (LoLA, ReLA),
    as opposed to trained action-space weights (TD3(I), WSRL, ReLA-a) or a state-dependent
    latent (TD3-z): only then do "the adapted latent" and its cosine to z_r exist."""
    from sb3_latent.lola import LoLA
    from sb3_latent.rela import ReLA

    return isinstance(model, LoLA) or (type(model) is ReLA and model.policy.adapt == "z")


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One cell of the grid."""

    bfm: str
    task: str
    algo: str
    seed: int
    episodes: int
    eval_every: int
    eval_episodes: int
    #: Hyperparameters that replace the zoo entry's, e.g. ``(("learning_rate", 0.05),)`` (sweeps).
    overrides: tuple[tuple[str, Any], ...] = ()
    #: ``torch.set_float32_matmul_precision`` of the run ("medium": bf16 matmuls on AMX CPUs).
    matmul_precision: str = "highest"

    @property
    def name(self) -> str:
        """The run's algorithm label in the results: its zoo name, and its overrides if any."""
        if not self.overrides:
            return self.algo
        return self.algo + "[" + ",".join(f"{key}={value}" for key, value in self.overrides) + "]"


def build_model(spec: RunSpec):
    """The algorithm of ``spec`` with its zoo hyperparameters, on the task's latent env (LoLA,
    TD3-z) or on the task env with the latent env's BFM (ReLA, the TD3 baselines). The latent
    env is returned too: it holds the BFM and z_r for the evaluation."""
    from sb3_latent.envs import parse_env_id
    from sb3_latent.latent_env import BFMLatentEnv, latent_env_id
    from sb3_latent.zoo import LATENT_ACTION_ALGOS, action_noise, algorithms, zoo_hyperparams

    env = BFMLatentEnv(spec.task, bfm=spec.bfm, seed=spec.seed)  # a folder or a shipped model's name
    latent = spec.algo in LATENT_ACTION_ALGOS
    params = zoo_hyperparams(spec.algo, latent_env_id(*parse_env_id(spec.task)) if latent else spec.task)
    params.pop("n_timesteps", None)
    for key, value in spec.overrides:
        # A dotted key sets one entry of a dict-valued hyperparameter: policy_kwargs.log_std_init.
        outer, _, inner = key.partition(".")
        if not inner:
            params[key] = value
            continue
        entries = params.get(outer) or {}
        if not isinstance(entries, dict):
            raise ValueError(f"--set {key}: zoo_hyperparams/{spec.algo}.yml's {outer!r} is {entries!r}, not a dict")
        params[outer] = {**entries, inner: value}
    params = action_noise(params, (env if latent else env.task_env).action_space.shape[0])
    policy = params.pop("policy", "BFMPolicy")
    if not latent:
        params["bfm"] = env.bfm
    return algorithms()[spec.algo](policy, env if latent else env.task_env, seed=spec.seed, **params), env


def evaluate(model, env, n_episodes: int, seed: int) -> tuple[np.ndarray, float]:
    """Returns of ``model``'s deterministic policy over ``n_episodes`` batched task episodes, and
    the cosine of its latent to z_r (NaN for action-space policies)."""
    import gymnasium as gym
    import torch

    from sb3_latent.bfm.zero_shot import episode_returns

    bfm, z_r = env.bfm, torch.as_tensor(env.z_r)
    latent_actions = model.action_space.shape == env.action_space.shape
    cos = math.nan

    def policy(obs: np.ndarray) -> np.ndarray:
        nonlocal cos
        action, _ = model.predict(obs, deterministic=True)
        if not latent_actions:
            return action
        z = bfm.project_z(action)
        if math.isnan(cos):
            cos = float(torch.nn.functional.cosine_similarity(z, z_r.expand_as(z), dim=-1).mean())
        return bfm.act(obs, z).numpy()

    envs = gym.make_vec(env.task_id, num_envs=n_episodes)
    try:
        with torch.no_grad():
            returns = episode_returns(envs, policy, seed)
    finally:
        envs.close()
    if not searches_latents(model):
        cos = math.nan
    elif not latent_actions:
        cos = float(torch.nn.functional.cosine_similarity(torch.as_tensor(model.z).flatten(), z_r, dim=0))
    return returns, cos


def final_latent(model, env) -> np.ndarray | None:
    """The adapted latent of a latent-space algorithm (LoLA's mean, ReLA's z), else None."""
    import torch

    if not searches_latents(model):
        return None
    if model.action_space.shape == env.action_space.shape:
        action, _ = model.predict(env.observation_space.sample()[None], deterministic=True)
        return env.bfm.project_z(torch.as_tensor(action[0])).numpy()
    return np.asarray(model.z).reshape(-1)


def run_one(spec: RunSpec, gym_packages: tuple[str, ...] = ()) -> tuple[list[dict[str, Any]], np.ndarray | None]:
    """Adapt and evaluate one (BFM, task, algorithm, seed): one row per evaluation point, and
    the final latent (for the trajectory plot) where the algorithm has one.

    :param gym_packages: modules to import first (those registering the task, in a Ray worker)
    """
    import torch

    for module in gym_packages:
        importlib.import_module(module)
    torch.set_num_threads(1)
    torch.set_float32_matmul_precision(spec.matmul_precision)
    start = time.time()
    model, env = build_model(spec)
    rows: list[dict[str, Any]] = []
    zero_shot = None
    for episodes in range(0, spec.episodes + 1, spec.eval_every):
        # Learn up to the point's cumulative budget. An algorithm that steps in blocks (one LoLA
        # update is k x m x n env steps) may pass it by less than one block; the overshoot does
        # not accumulate, and ``env_steps`` records the true count.
        remaining = episodes * episode_steps(spec.task) - model.num_timesteps
        if remaining > 0:
            model.learn(remaining, reset_num_timesteps=False)
        returns, cos = evaluate(model, env, spec.eval_episodes, seed=10_000 + spec.seed)
        zero_shot = returns.mean() if zero_shot is None else zero_shot
        improvement = 100.0 * (returns.mean() - zero_shot) / abs(zero_shot) if abs(zero_shot) >= 1.0 else math.nan
        rows.append(
            {
                "bfm": spec.bfm,
                "task": spec.task,
                "algo": spec.name,
                "seed": spec.seed,
                "episodes": episodes,
                "env_steps": int(model.num_timesteps),
                "return_mean": float(returns.mean()),
                "return_std": float(returns.std()),
                "zero_shot": float(zero_shot),
                "improvement_pct": improvement,
                "cos_sim_zr": cos,
                "wall_s": round(time.time() - start, 1),
            }
        )
    return rows, final_latent(model, env)


def finished_runs(csv_path: Path, specs: list[RunSpec]) -> set[RunSpec]:
    """Specs whose evaluations are all in the CSV already.

    :raise ValueError: if the CSV holds a run of a spec evaluated at other points (another
        ``--episodes`` or ``--eval-every``): resuming would mix two protocols in one run's curve.
    """
    if not csv_path.exists():
        return set()
    points: dict[tuple[str, str, str, int], set[int]] = {}
    with csv_path.open() as f:
        for r in csv.DictReader(f):
            points.setdefault((r["bfm"], r["task"], r["algo"], int(r["seed"])), set()).add(int(r["episodes"]))
    finished = set()
    for spec in specs:
        have = points.get((spec.bfm, spec.task, spec.name, spec.seed))
        if have is None:
            continue
        wanted = set(range(0, spec.episodes + 1, spec.eval_every))
        if have != wanted:
            raise ValueError(
                f"{csv_path}: {spec.name} on {spec.task}, seed {spec.seed}, is evaluated there at episodes {sorted(have)}, "
                f"but this command evaluates it at {sorted(wanted)} (--episodes {spec.episodes} --eval-every "
                f"{spec.eval_every}): give this command another --out"
            )
        finished.add(spec)
    return finished


def latent_key(spec: RunSpec) -> str:
    return f"{spec.name}|{spec.task}|{spec.seed}"


@contextlib.contextmanager
def locked(csv_path: Path) -> Iterator[None]:
    """Hold an exclusive lock on the grid folder (``runs.lock`` beside ``runs.csv``), so that two
    commands writing the same ``--out`` append whole rows and never lose each other's latents."""
    with csv_path.with_suffix(".lock").open("a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def save_result(csv_path: Path, spec: RunSpec, result: tuple[list[dict[str, Any]], np.ndarray | None]) -> None:
    """Add a finished run's final latent to ``latents.npz`` (rewritten through a temporary file, so
    that a reader never sees half of it), then append its rows to the CSV (which mark the run as
    finished), under the folder's lock."""
    rows, latent = result
    with locked(csv_path):
        if latent is not None:
            store = csv_path.with_name("latents.npz")
            latents = {}
            if store.exists():
                with np.load(store) as stored:  # closed before the file is replaced
                    latents = dict(stored)
            latents[latent_key(spec)] = latent
            partial = store.with_name(f".{store.name}.partial.npz")
            np.savez(partial, **latents)
            os.replace(partial, store)
        append_rows(csv_path, rows)


def append_rows(csv_path: Path, rows: list[dict[str, Any]]) -> None:
    new = not csv_path.exists()
    with csv_path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=FIELDS)
        if new:
            writer.writeheader()
        writer.writerows(rows)


def run_grid(
    specs: list[RunSpec], csv_path: Path, use_ray: bool = False, address: str | None = None, gym_packages: tuple[str, ...] = ()
) -> list[str]:
    """Run the unfinished specs, sequentially or as one Ray task each; rows are written to the
    CSV as each run finishes, so a killed grid only redoes the runs in flight. Each run imports
    ``gym_packages`` first. A run that raises does not stop the others: it is reported.

    :return: one line per failed run (its spec and error); the next call retries them.
    """
    from tqdm import tqdm

    finished = finished_runs(csv_path, specs)
    todo = [s for s in specs if s not in finished]
    print(f"{len(specs) - len(todo)} of {len(specs)} runs already in {csv_path}; running {len(todo)}")
    failures = []

    def failed(spec: RunSpec, error: BaseException) -> None:
        failures.append(f"{spec.name} on {spec.task}, seed {spec.seed}: {type(error).__name__}: {error}")
        print(f"run failed (the others go on): {failures[-1]}", file=sys.stderr)

    if not use_ray:
        for spec in tqdm(todo, desc="adaptation runs"):
            try:
                result = run_one(spec, gym_packages)
            except Exception as error:  # reported, and retried by the next call
                failed(spec, error)
                continue
            save_result(csv_path, spec, result)
        return failures
    import ray

    ray.init(address=address, ignore_reinit_error=True, include_dashboard=False)
    remote_run = ray.remote(num_cpus=1)(run_one)
    pending = {remote_run.remote(spec, gym_packages): spec for spec in todo}
    with tqdm(total=len(todo), desc="adaptation runs (ray)") as bar:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                spec = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayError as error:  # the run raised, or its worker died
                    failed(spec, getattr(error, "cause", None) or error)
                else:
                    save_result(csv_path, spec, result)
                bar.update(1)
    return failures


def build_specs(args: argparse.Namespace) -> list[RunSpec]:
    """The grid's runs; ``args`` as :func:`main` completes them (budgets and seeds filled in from the preset)."""
    from sb3_latent.bfm.pretrained import pretrained_path
    from sb3_latent.envs import env_id, task_names

    # A shipped model is keyed by its name (the CSV then resumes on any clone), a folder by its path.
    bfm = args.bfm if Path(args.bfm).is_dir() else pretrained_path(args.bfm).name
    domain = args.domain
    tasks = [env_id(domain, t) for t in (args.tasks.split(",") if args.tasks else task_names(domain))]
    seeds = range(args.seed_offset, args.seed_offset + args.seeds)
    return [
        RunSpec(
            bfm=bfm,
            task=task,
            algo=algo,
            seed=seed,
            episodes=args.episodes,
            eval_every=args.eval_every,
            eval_episodes=args.eval_episodes,
            overrides=overrides,
            matmul_precision=args.matmul_precision,
        )
        for algo in args.algos.split(",")
        for overrides in parse_sweep(args.overrides)
        for task in tasks
        for seed in seeds
    ]


def parse_sweep(items: list[str]) -> list[tuple[tuple[str, Any], ...]]:
    """``--set`` items ``KEY=V1[,V2...]`` (values parsed as YAML) -> the grid of their
    combinations, one tuple of ``(key, value)`` overrides per point (``[()]`` without items).
    ``KEY.SUBKEY=...`` sweeps one entry of a dict-valued hyperparameter (``policy_kwargs.log_std_init=-2.3,-0.69``)."""
    import itertools

    import yaml

    axes = []
    for item in items:
        key, sep, values = item.partition("=")
        if not sep or not key or not values:
            raise SystemExit(f"--set {item!r}: expected KEY=VALUE or KEY=V1,V2,...")
        axis = [(key, yaml.safe_load(value)) for value in values.split(",")]
        if any(isinstance(value, (dict, list)) for _, value in axis):
            raise SystemExit(f"--set {item!r}: values must be scalars; set one entry of a dict with KEY.SUBKEY=VALUE")
        axes.append(axis)
    return [tuple(point) for point in itertools.product(*axes)]


def main(argv: list[str] | None = None) -> None:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    parser.add_argument("--algos", default="lola")
    parser.add_argument("--bfm", default="pointmass_maze_fb", help="a shipped model name or a checkpoint folder")
    parser.add_argument("--domain", default="pointmass_maze")
    parser.add_argument("--tasks", default=None, help="comma-separated task names (default: all of the domain)")
    parser.add_argument("--seeds", type=int, default=None)
    parser.add_argument(
        "--seed-offset", type=int, default=0, help="first seed (e.g. keep sweep seeds apart from evaluation seeds)"
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=V1[,V2...]",
        help="override a zoo hyperparameter; several values sweep it (the grid of all --set axes)",
    )
    parser.add_argument(
        "--matmul-precision",
        choices=("highest", "high", "medium"),
        default="highest",
        help="torch.set_float32_matmul_precision in each run ('medium': bf16 matmuls on CPUs with AMX)",
    )
    parser.add_argument("--episodes", type=int, default=None)
    parser.add_argument("--eval-every", type=int, default=None)
    parser.add_argument("--eval-episodes", type=int, default=None)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/adaptation_cpu"))
    parser.add_argument("--ray", action="store_true", help="one Ray task per run")
    parser.add_argument("--address", default=None, help="Ray cluster address (default: start Ray locally)")
    parser.add_argument(
        "--gym-packages",
        nargs="+",
        default=[],
        metavar="MODULE",
        help="modules registering tasks (sb3_latent.envs.register_task), imported here and by every run",
    )
    args = parser.parse_args(argv)
    for module in args.gym_packages:
        importlib.import_module(module)
    for flag in ("episodes", "eval_every", "eval_episodes", "seeds"):
        value = getattr(args, flag)
        if value is None:
            setattr(args, flag, PRESETS[args.preset][flag])
        elif value < 1:
            parser.error(f"--{flag.replace('_', '-')} {value}: expected >= 1")
    if args.episodes % args.eval_every:
        parser.error(
            f"--episodes {args.episodes} is not a multiple of --eval-every {args.eval_every}: the last evaluation would come "
            "before the budget ends"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    csv_path = args.out / "runs.csv"
    failures = run_grid(
        build_specs(args), csv_path, use_ray=args.ray, address=args.address, gym_packages=tuple(args.gym_packages)
    )
    if csv_path.exists():
        print(f"wrote {write_report(csv_path, 'python ' + ' '.join(sys.argv))}")
    exit_if_failed(failures)


def exit_if_failed(failures: list[str]) -> None:
    """List :func:`run_grid`'s failed runs on stderr and exit with status 1, if there are any."""
    if failures:
        print(f"{len(failures)} run(s) failed (the rest are saved; the same command retries them):", file=sys.stderr)
        print("\n".join(failures), file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    run_cli(main)
