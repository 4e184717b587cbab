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
the grid restarts. The aggregate (rliable IQM with 95% bootstrap intervals over tasks x
seeds), a markdown table and the plots land next to the CSV.

Algorithms are built from ``zoo_hyperparams/<algo>.yml`` (the env's entry, else
``default``), the same files as ``python -m sb3_latent.train``. ``--gym-packages`` names modules that
register tasks (:func:`sb3_latent.envs.register_task`), imported by the driver and by every run, as
rl-zoo3's flag of that name.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import importlib
import math
import platform
import re
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from sb3_latent.cli import ArgumentParser, run_cli

PRESETS = {
    # Sized so that LoLA over the 7 pointmass tasks x 3 seeds runs in well under an hour here.
    "cpu": {"episodes": 20, "eval_every": 2, "eval_episodes": 10, "seeds": 3},
    "paper": {"episodes": 300, "eval_every": 10, "eval_episodes": 50, "seeds": 5},
}
FIELDS = [
    "bfm",
    "task",
    "algo",
    "seed",
    "episodes",
    "env_steps",
    "return_mean",
    "return_std",
    "zero_shot",
    "improvement_pct",
    "cos_sim_zr",
    "wall_s",
]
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


def zoo_hyperparams(algo: str, env_id: str) -> dict[str, Any]:
    """The zoo YAML entry of ``algo`` for ``env_id`` (else its ``default``)."""
    import yaml

    from sb3_latent.zoo import ZOO_HYPERPARAMS_DIR

    path = ZOO_HYPERPARAMS_DIR / f"{algo}.yml"
    entries = yaml.safe_load(path.read_text())
    if env_id not in entries and "default" not in entries:
        raise ValueError(f"{path}: no entry for {env_id!r} and no 'default'")
    params = dict(entries.get(env_id, entries.get("default")))
    if isinstance(params.get("policy_kwargs"), str):
        # rl-zoo3 runs such a string as Python; this grid reads the YAML's data only.
        raise ValueError(f"{path}: policy_kwargs is the string {params['policy_kwargs']!r}; write it as a YAML mapping")
    return params


def build_model(spec: RunSpec):
    """The algorithm of ``spec`` with its zoo hyperparameters, on the task's latent env (LoLA,
    TD3-z) or on the task env with the latent env's BFM (ReLA, the TD3 baselines). The latent
    env is returned too: it holds the BFM and z_r for the evaluation."""
    from stable_baselines3.common.noise import NormalActionNoise

    from sb3_latent.envs import parse_env_id
    from sb3_latent.latent_env import BFMLatentEnv, latent_env_id
    from sb3_latent.zoo import LATENT_ACTION_ALGOS, algorithms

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
    noise_type, noise_std = params.pop("noise_type", None), params.pop("noise_std", 0.0)
    if noise_type == "normal":
        n_actions = (env if latent else env.task_env).action_space.shape[0]
        params["action_noise"] = NormalActionNoise(np.zeros(n_actions), noise_std * np.ones(n_actions))
    elif noise_type is not None:
        raise ValueError(f"zoo_hyperparams/{spec.algo}.yml: noise_type {noise_type!r} is not supported here (use 'normal')")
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
    """Specs whose final evaluation row is already in the CSV."""
    if not csv_path.exists():
        return set()
    with csv_path.open() as f:
        done = {(r["bfm"], r["task"], r["algo"], int(r["seed"]), int(r["episodes"])) for r in csv.DictReader(f)}
    return {s for s in specs if (s.bfm, s.task, s.name, s.seed, s.episodes) in done}


def latent_key(spec: RunSpec) -> str:
    return f"{spec.name}|{spec.task}|{spec.seed}"


def save_result(csv_path: Path, spec: RunSpec, result: tuple[list[dict[str, Any]], np.ndarray | None]) -> None:
    """Append a finished run's rows to the CSV and its final latent to ``latents.npz``."""
    rows, latent = result
    if latent is not None:
        store = csv_path.with_name("latents.npz")
        latents = dict(np.load(store)) if store.exists() else {}
        latents[latent_key(spec)] = latent
        np.savez(store, **latents)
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
) -> None:
    """Run the unfinished specs, sequentially or as one Ray task each; rows are written to the
    CSV as each run finishes, so a killed grid only redoes the runs in flight. Each run imports
    ``gym_packages`` first."""
    from tqdm import tqdm

    todo = [s for s in specs if s not in finished_runs(csv_path, specs)]
    print(f"{len(specs) - len(todo)} of {len(specs)} runs already in {csv_path}; running {len(todo)}")
    if not use_ray:
        for spec in tqdm(todo, desc="adaptation runs"):
            save_result(csv_path, spec, run_one(spec, gym_packages))
        return
    import ray

    ray.init(address=address, ignore_reinit_error=True, include_dashboard=False)
    remote_run = ray.remote(num_cpus=1)(run_one)
    pending = {remote_run.remote(spec, gym_packages): spec for spec in todo}
    with tqdm(total=len(todo), desc="adaptation runs (ray)") as bar:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                save_result(csv_path, pending.pop(ref), ray.get(ref))
                bar.update(1)


def read_rows(csv_path: Path) -> list[dict[str, Any]]:
    with csv_path.open() as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        for key in ("seed", "episodes", "env_steps"):
            row[key] = int(row[key])
        for key in ("return_mean", "return_std", "zero_shot", "improvement_pct", "cos_sim_zr", "wall_s"):
            row[key] = float(row[key])
    return rows


def aggregate(
    rows: list[dict[str, Any]], key: str = "improvement_pct", reps: int = 2000
) -> dict[str, dict[int, tuple[float, float, float]]]:
    """rliable IQM and 95% bootstrap interval of ``key`` over tasks x seeds (the runs pooled, not stratified by task), per
    algorithm and evaluation point: ``{algo: {episodes: (iqm, low, high)}}``. Runs whose
    value is NaN (zero-shot near 0, or no latent) are left out."""
    from rliable import library as rly
    from rliable import metrics

    out: dict[str, dict[int, tuple[float, float, float]]] = {}
    for algo in sorted({r["algo"] for r in rows}):
        out[algo] = {}
        for episodes in sorted({r["episodes"] for r in rows if r["algo"] == algo}):
            values = np.array([r[key] for r in rows if r["algo"] == algo and r["episodes"] == episodes])
            values = values[np.isfinite(values)]
            if len(values) == 0:
                continue
            # The same CSV always gives the same intervals. rliable 1.2 hands its random_state to
            # arch 7, which ignores it and draws from NumPy's global generator: seed that one.
            np.random.seed(0)
            point, interval = rly.get_interval_estimates(
                {algo: values.reshape(-1, 1)}, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=reps
            )
            out[algo][episodes] = (float(point[algo][0]), float(interval[algo][0, 0]), float(interval[algo][1, 0]))
    return out


def plot_curves(stats: dict[str, dict[int, tuple[float, float, float]]], ylabel: str, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for algo, points in stats.items():
        if not points:
            continue
        x = np.array(sorted(points))
        iqm, low, high = (np.array([points[e][i] for e in x]) for i in range(3))
        ax.plot(x, iqm, label=algo, marker=".")
        ax.fill_between(x, low, high, alpha=0.2)
    ax.axhline(0.0 if "improvement" in ylabel else 1.0, color="gray", lw=0.8, ls="--")
    ax.set_xlabel("episodes of adaptation")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)


def plot_maze_trajectories(csv_path: Path, algo: str, seed: int = 0) -> Path | None:
    """Paper Figure 3 in 2-D: per pointmass task, one episode of the zero-shot policy and of
    ``algo``'s adapted latent (run ``seed``), from the same start, drawn over the maze."""
    store = csv_path.with_name("latents.npz")
    if not store.exists():
        return None
    import gymnasium as gym
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from sb3_latent.bfm import infer_task_z, load_bfm
    from sb3_latent.bfm.pretrained import bfm_folder
    from sb3_latent.data.coverage import draw_maze
    from sb3_latent.envs import parse_env_id

    latents = np.load(store)
    rows = read_rows(csv_path)
    cells = sorted(
        {(r["bfm"], r["task"]) for r in rows if r["algo"] == algo and parse_env_id(r["task"])[0] == "pointmass_maze"}
    )
    cells = [(bfm, task) for bfm, task in cells if f"{algo}|{task}|{seed}" in latents]
    if not cells:
        return None
    fig, axes = plt.subplots(1, len(cells), figsize=(2.6 * len(cells), 2.9), squeeze=False)
    for ax, (bfm_path, task) in zip(axes[0], cells, strict=False):
        bfm = load_bfm(bfm_folder(bfm_path))
        z = torch.stack([infer_task_z(bfm, task), torch.as_tensor(latents[f"{algo}|{task}|{seed}"])])
        envs = gym.make_vec(task, num_envs=2)
        obs, _ = envs.reset(seed=[7, 7])
        path = [obs[:, :2]]
        with torch.no_grad():
            for _ in range(EPISODE_STEPS):
                obs, *_ = envs.step(bfm.act(obs, z).numpy())
                path.append(obs[:, :2])
        envs.close()
        path = np.stack(path)
        draw_maze(ax)
        ax.plot(path[:, 0, 0], path[:, 0, 1], color="tab:gray", lw=1.2, label="zero-shot")
        ax.plot(path[:, 1, 0], path[:, 1, 1], color="tab:red", lw=1.2, label=f"{algo} (seed {seed})")
        ax.scatter(*path[0, 0], color="black", s=12, zorder=4)
        ax.set_title(parse_env_id(task)[1], fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0][0].legend(fontsize=6, loc="lower left")
    fig.tight_layout()
    # Sweep labels such as "lola[learning_rate=0.1]" hold characters that break file names and markdown links.
    png = csv_path.with_name(f"trajectories_{re.sub(r'[^A-Za-z0-9_.-]+', '_', algo).strip('_')}.png")
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return png


def split_variants(rows: list[dict[str, Any]]) -> tuple[list[str], list[str]]:
    """(algorithms run on the whole grid, variants run on only part of it). IQMs over different
    runs are not comparable, so the variants (e.g. a remedy tried on 3 of 7 tasks) get their own
    plot and table, next to their base algorithm on the same runs."""
    grids = {algo: {(r["task"], r["seed"]) for r in rows if r["algo"] == algo} for algo in sorted({r["algo"] for r in rows})}
    largest = max(len(cells) for cells in grids.values())
    full = [algo for algo, cells in grids.items() if len(cells) == largest]
    return full, [algo for algo in grids if algo not in full]


def improvement_lines(rows: list[dict[str, Any]], improvement: dict[str, dict[int, tuple[float, float, float]]]) -> list[str]:
    lines = ["| algo | episodes | IQM improvement % [95% CI] | mean return | runs in % |", "|---|---|---|---|---|"]
    for algo, points in improvement.items():
        for episodes in sorted({r["episodes"] for r in rows if r["algo"] == algo}):
            cell = [r for r in rows if r["algo"] == algo and r["episodes"] == episodes]
            finite = sum(np.isfinite(r["improvement_pct"]) for r in cell)
            iqm = points.get(episodes)
            text = f"{iqm[0]:+.1f} [{iqm[1]:+.1f}, {iqm[2]:+.1f}]" if iqm else "n/a"
            lines.append(
                f"| {algo} | {episodes} | {text} | {np.mean([r['return_mean'] for r in cell]):.1f} | {finite}/{len(cell)} |"
            )
    return lines


#: A line of the report after which its text is written by hand: :func:`write_report` keeps it.
HAND_WRITTEN_MARKER = (
    "<!-- Written by hand: benchmarks/adaptation.py keeps everything from this line on when it rewrites the report. -->"
)


def write_report(csv_path: Path, command: str) -> Path:
    """The markdown table (IQM improvement and return per algorithm and evaluation point) and
    the two plots (paper Figure 4 top and bottom); variants run on part of the grid get a third
    plot and a table beside their base algorithm on the same runs. Text written by hand after
    :data:`HAND_WRITTEN_MARKER` (which ends every report) in an existing report is kept; an
    existing report without the marker is renamed ``adaptation.earlier.md``, never overwritten."""
    from sb3_latent.bfm.train import unused_name
    from sb3_latent.envs import parse_env_id

    all_rows = read_rows(csv_path)
    full, variants = split_variants(all_rows)
    rows = [r for r in all_rows if r["algo"] in full]
    improvement = aggregate(rows, "improvement_pct")
    cosine = aggregate(rows, "cos_sim_zr")
    out_dir = csv_path.parent
    plot_curves(improvement, "improvement over zero-shot (%), IQM", out_dir / "improvement.png")
    plot_curves(cosine, "cos(z, z_r), IQM", out_dir / "cos_sim_zr.png")
    tasks = sorted({r["task"] for r in rows})
    seeds = sorted({r["seed"] for r in rows})
    lines = [
        "# Adaptation results",
        "",
        f"Command (the last one to write this report; `{csv_path.name}` holds the runs of every command given this folder): "
        f"`{command}`  ",
        f"Machine: {platform.machine()}, {platform.processor() or 'cpu'}; one torch thread per run. "
        f"{len(tasks)} tasks x {len(seeds)} seeds; CSV: `{csv_path.name}`.",
        "",
        "Improvement over zero-shot in %, IQM over tasks x seeds with a 95% bootstrap interval over the runs (pooled across "
        "tasks, not stratified) "
        "(rliable). Runs whose zero-shot return is below 1 have no defined % and are left out of that column. "
        "A point is labelled with its budget in episodes (1000 env steps; 300 on HumEnv); an algorithm that learns in blocks "
        "(one LoLA update "
        "is its trajectories x lookahead steps) may pass a budget by up to one block (the last one too, unless it is a "
        "multiple of "
        "the block), so such a point can have had up to one block more interaction (the CSV's `env_steps` is exact). Each "
        "run used the torch matmul precision "
        "of the command that ran it, which the CSV does not record.",
        "",
        "![improvement](improvement.png) ![cosine](cos_sim_zr.png)",
        "",
        *improvement_lines(rows, improvement),
    ]
    if variants:
        cells = {(r["task"], r["seed"]) for r in all_rows if r["algo"] in variants}
        bases = {algo.split("[")[0] for algo in variants}
        variant_rows = [
            r for r in all_rows if (r["task"], r["seed"]) in cells and (r["algo"] in variants or r["algo"] in bases)
        ]
        variant_improvement = aggregate(variant_rows, "improvement_pct")
        plot_curves(variant_improvement, "improvement over zero-shot (%), IQM", out_dir / "improvement_variants.png")
        variant_tasks = sorted({parse_env_id(task)[1] for task, _ in cells})
        lines += [
            "",
            f"Variants run on part of the grid ({', '.join(variant_tasks)}), beside their base algorithm on the same runs:",
            "",
            "![variants](improvement_variants.png)",
            "",
            *improvement_lines(variant_rows, variant_improvement),
        ]
    rows = all_rows
    lines += [
        "",
        "Per task: zero-shot and final return, mean over seeds (min-max in brackets).",
        "",
        "| algo | task | seeds | episodes | zero-shot | final return |",
        "|---|---|---|---|---|---|",
    ]
    for algo in sorted({r["algo"] for r in rows}):
        for task in tasks:
            cell = [r for r in rows if r["algo"] == algo and r["task"] == task]
            if not cell:
                continue
            last = max(r["episodes"] for r in cell)
            final = np.array([r["return_mean"] for r in cell if r["episodes"] == last])
            zero = np.array([r["return_mean"] for r in cell if r["episodes"] == 0])
            lines.append(
                f"| {algo} | {parse_env_id(task)[1]} | {len(final)} | {last} "
                f"| {zero.mean():.1f} [{zero.min():.1f}-{zero.max():.1f}] "
                f"| {final.mean():.1f} [{final.min():.1f}-{final.max():.1f}] |"
            )
    for algo in sorted({r["algo"] for r in rows}):
        png = plot_maze_trajectories(csv_path, algo)
        if png is not None:
            lines += [
                "",
                f"Trajectories of the zero-shot policy (gray) and {algo}'s adapted latent (red), seed 0:",
                "",
                f"![trajectories]({png.name})",
            ]
    report = out_dir / "adaptation.md"
    text = "\n".join(lines) + "\n\n"
    hand_written = HAND_WRITTEN_MARKER + "\n"
    if report.exists():
        earlier = report.read_text()
        if HAND_WRITTEN_MARKER in earlier:
            hand_written = earlier[earlier.index(HAND_WRITTEN_MARKER) :]
        else:
            # A report edited by hand without the marker: keep it beside the new one, never overwrite it.
            earlier_copy = unused_name(report.with_name("adaptation.earlier.md"))
            report.rename(earlier_copy)
            print(f"kept the earlier report as {earlier_copy}")
    # The marker ends every report, so the next rewrite keeps whatever is written below it.
    report.write_text(text + hand_written)
    return report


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
    run_grid(build_specs(args), csv_path, use_ray=args.ray, address=args.address, gym_packages=tuple(args.gym_packages))
    print(f"wrote {write_report(csv_path, 'python ' + ' '.join(sys.argv))}")


if __name__ == "__main__":
    run_cli(main)
