"""Where does a BFM's value reach? Maps of V(s) = psi(s, pi_{z_r}(s), z_r)^T w_r over the maze.

For each pointmass reach task, the task's reward weights w_r and zero-shot latent z_r are
inferred from the task reward, and the model's own estimate of the discounted return of its
zero-shot policy from s, psi(s, pi_{z_r}(s), z_r)^T w_r (F^T w_r for FB), is drawn over a grid
of positions at zero velocity, with the maze walls and the task start box. It is on the scale of
the reward (returns of at most 1 / (1 - gamma) for rewards in [0, 1]); F^T z_r, which FB's actor
maximises, has the same shape and sqrt(d) / |w_r| times its scale. A task is in reach of
pi_{z_r} only if the value rises from the start box towards the target, through the doorways: a
value confined to the target's room (or to its neighbours) is why a policy stays where it starts.

Usage::

    python benchmarks/value_map.py [--bfm pointmass_maze_fb] [--grid 57] [--out benchmarks/results/value_map.png]

It prints, per task, the mean value in each room (free-space grid points), and writes the PNG
and that table (as ``.md`` next to it).
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import sb3_latent  # noqa: E402,F401  (registers the ids)
from sb3_latent.bfm import load_bfm, task_reward_weights  # noqa: E402
from sb3_latent.bfm.pretrained import bfm_folder  # noqa: E402
from sb3_latent.cli import ArgumentParser, run_cli  # noqa: E402
from sb3_latent.envs import env_id  # noqa: E402
from sb3_latent.envs.pointmass import (  # noqa: E402
    JOINT_LIMIT,
    ROOM_NAMES,
    TASK_START_HIGH,
    TASK_START_LOW,
    WALL_HALF_LENGTH,
    WALL_HALF_THICKNESS,
    in_free_space,
    room_of,
)

REACH_TASKS = ("reach_top_left", "reach_top_right", "reach_bottom_left", "reach_bottom_right")


@torch.no_grad()
def value_grid(bfm, task: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(positions ``[n, n, 2]``, row 0 at the top; values ``[n, n]``, NaN inside walls) of
    psi(s, pi_{z_r}(s), z_r)^T w_r at zero velocity."""
    axis = np.linspace(-JOINT_LIMIT, JOINT_LIMIT, n)
    xy = np.stack(np.meshgrid(axis, axis[::-1]), axis=-1)
    obs = np.concatenate([xy.reshape(-1, 2), np.zeros((n * n, 2))], axis=1).astype(np.float32)
    w_r = task_reward_weights(bfm, env_id("pointmass_maze", task))
    z = bfm.project_z(w_r).reshape(1, -1).expand(n * n, -1)
    action = bfm.act(obs, z)
    value = (bfm.successor_features(obs, action, z) @ w_r).reshape(n, n).cpu().numpy()
    return xy, np.where(in_free_space(xy), value, np.nan)


def draw_walls(ax) -> None:
    reach, half = WALL_HALF_LENGTH, WALL_HALF_THICKNESS
    for x0, y0, w, h in ((-reach, -half, 2 * reach, 2 * half), (-half, -reach, 2 * half, 2 * reach)):
        ax.add_patch(plt.Rectangle((x0, y0), w, h, color="black"))
    low, high = TASK_START_LOW, TASK_START_HIGH
    ax.add_patch(plt.Rectangle(tuple(low), *(high - low), fill=False, edgecolor="white", linestyle="--", label="task start"))


def main(argv: list[str] | None = None) -> str:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bfm", default="pointmass_maze_fb", help="a shipped model's name or a checkpoint folder")
    parser.add_argument("--grid", type=int, default=57, help="grid points per axis")
    parser.add_argument("--out", default="benchmarks/results/value_map.png")
    args = parser.parse_args(argv)
    if args.grid < 2:
        raise SystemExit(f"--grid {args.grid}: expected at least 2 points per axis")
    bfm = load_bfm(bfm_folder(args.bfm))
    if bfm.domain not in (None, "pointmass_maze"):
        raise SystemExit(f"--bfm {args.bfm}: a {bfm.domain} model; the value map is drawn over the pointmass maze")
    lines = [
        f"psi(s, pi_z_r(s), z_r)^T w_r of `{args.bfm}` (its estimate of the discounted return of pi_z_r from s, on the "
        "reward's "
        f"scale: at most {1 / (1 - bfm.config.discount):.0f} for rewards in [0, 1]) at zero velocity, mean over each room's "
        "free-space grid points:",
        "",
    ]
    lines += ["| task | " + " | ".join(ROOM_NAMES) + " |", "|---|" + "---:|" * len(ROOM_NAMES)]
    fig, axes = plt.subplots(1, len(REACH_TASKS), figsize=(4.2 * len(REACH_TASKS), 4), constrained_layout=True)
    for ax, task in zip(axes, REACH_TASKS, strict=False):
        xy, value = value_grid(bfm, task, args.grid)
        rooms = room_of(xy)
        lines.append(
            f"| {task} | "
            + " | ".join(f"{np.nanmean(np.where(rooms == r, value, np.nan)):.1f}" for r in range(len(ROOM_NAMES)))
            + " |"
        )
        edge = JOINT_LIMIT * (1 + 1 / (args.grid - 1))  # pixels centred on the grid points
        image = ax.imshow(value, extent=(-edge, edge, -edge, edge), cmap="viridis")
        draw_walls(ax)
        ax.set_title(task)
        ax.set_xticks([])
        ax.set_yticks([])
        fig.colorbar(image, ax=ax, shrink=0.8)
    axes[0].legend(loc="lower left", fontsize=8)
    fig.suptitle(f"psi(s, pi_z_r(s), z_r)^T w_r of {args.bfm}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=80)
    command = shlex.join(["python", "benchmarks/value_map.py", *(argv if argv is not None else sys.argv[1:])])
    lines += ["", f"Map: `{args.out}`. Command: `{command}`"]
    text = "\n".join(lines) + "\n"
    Path(args.out).with_suffix(".md").write_text(
        f"# Value map of `{args.bfm}`\n\n![value map]({Path(args.out).name})\n\n" + text
    )
    print(text)
    return text


if __name__ == "__main__":
    run_cli(main)
