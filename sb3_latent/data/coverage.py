"""How well a pointmass-maze dataset covers the maze.

Coverage is the fraction of the cells of a 20 x 20 grid over the arena ``[-0.3, 0.3]^2`` that
hold at least one visited position; room shares are the fraction of visited positions in
each of the four rooms (top-left, top-right, bottom-left, bottom-right). Some cells lie
inside the plus-shaped walls, so a perfect dataset scores a little under 1 unless contacts
let the ball's centre into their margins.

matplotlib (the ``plots`` extra) is only imported by :func:`plot_positions`.
"""

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sb3_latent.cli import ArgumentParser, run_cli
from sb3_latent.data.exorl import Transitions, load_transitions
from sb3_latent.envs.pointmass import ARENA_HALF_SIZE, ROOM_NAMES, WALL_HALF_LENGTH, WALL_HALF_THICKNESS, room_of

__all__ = [
    "GRID_BINS",
    "CoverageReport",
    "coverage_report",
    "draw_maze",
    "grid_coverage",
    "plot_positions",
    "positions",
    "room_shares",
]

GRID_BINS = 20


@dataclass
class CoverageReport:
    """
    :param steps: number of positions scored
    :param coverage: fraction of grid cells visited
    :param room_shares: fraction of positions per room, ordered as ``ROOM_NAMES``
        (top-left, top-right, bottom-left, bottom-right)
    """

    steps: int
    coverage: float
    room_shares: np.ndarray


def positions(transitions: Transitions) -> np.ndarray:
    """
    The positions a pointmass dataset visits: the first two observation entries of each
    transition's next observation (one per step).

    :param transitions: a pointmass-maze dataset
    :return: positions, ``(N, 2)``
    """
    if transitions.next_observation.ndim != 2 or transitions.next_observation.shape[1] != 4:
        raise ValueError(
            f"Expected pointmass observations (position 2, velocity 2), got shape {transitions.next_observation.shape}"
        )
    return transitions.next_observation[:, :2]


def _check_xy(xy: np.ndarray) -> np.ndarray:
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) == 0:
        raise ValueError(f"Expected a non-empty array of positions of shape (N, 2), got {xy.shape}")
    return xy


def grid_coverage(xy: np.ndarray, bins: int = GRID_BINS, half_size: float = ARENA_HALF_SIZE) -> float:
    """
    Fraction of the cells of a ``bins x bins`` grid over ``[-half_size, half_size]^2`` visited.

    Positions outside the square count in the nearest edge cell.

    :param xy: positions, ``(N, 2)``
    :param bins: cells per side
    :param half_size: half the side of the square
    :return: the visited fraction, in ``[0, 1]``
    """
    xy = _check_xy(xy)
    cells = np.clip(np.floor((xy + half_size) / (2 * half_size) * bins), 0, bins - 1).astype(np.int64)
    return len(np.unique(cells[:, 0] * bins + cells[:, 1])) / bins**2


def room_shares(xy: np.ndarray) -> np.ndarray:
    """
    :param xy: positions, ``(N, 2)``
    :return: fraction of positions in each room, ``(4,)``, ordered as ``ROOM_NAMES``
    """
    xy = _check_xy(xy)
    return np.bincount(room_of(xy), minlength=len(ROOM_NAMES)) / len(xy)


def coverage_report(xy: np.ndarray) -> CoverageReport:
    """
    :param xy: positions, ``(N, 2)``
    :return: the grid coverage and room shares of the positions
    """
    xy = _check_xy(xy)
    return CoverageReport(steps=len(xy), coverage=grid_coverage(xy), room_shares=room_shares(xy))


def draw_maze(axes) -> None:
    """Draw the maze's walls on matplotlib ``axes`` and frame the arena."""
    from matplotlib.patches import Rectangle

    wall = {"color": "black", "zorder": 3}
    long, thick = WALL_HALF_LENGTH, WALL_HALF_THICKNESS
    axes.add_patch(Rectangle((-long, -thick), 2 * long, 2 * thick, **wall))
    axes.add_patch(Rectangle((-thick, -long), 2 * thick, 2 * long, **wall))
    half = ARENA_HALF_SIZE
    axes.add_patch(Rectangle((-half, -half), 2 * half, 2 * half, fill=False, linewidth=2, edgecolor="black", zorder=3))
    axes.set_xlim(-half - 0.01, half + 0.01)
    axes.set_ylim(-half - 0.01, half + 0.01)
    axes.set_aspect("equal")
    axes.set_xticks(np.linspace(-half, half, 5))
    axes.set_yticks(np.linspace(-half, half, 5))


def plot_positions(
    xy: np.ndarray,
    path: str | os.PathLike,
    title: str | None = None,
    max_points: int = 100_000,
    seed: int = 0,
) -> Path:
    """
    Save a scatter plot of visited positions over the maze, walls drawn, as an image.

    :param xy: positions, ``(N, 2)``
    :param path: the image file to write (format from its suffix, e.g. ``.png``)
    :param title: the plot title
    :param max_points: plot at most this many positions (a uniform subsample)
    :param seed: seed of the subsample
    :return: the path written
    """
    # A bare Figure draws without pyplot, so no backend or global state is touched.
    from matplotlib.figure import Figure

    xy = _check_xy(xy)
    if len(xy) > max_points:
        xy = xy[np.random.default_rng(seed).choice(len(xy), max_points, replace=False)]
    figure = Figure(figsize=(4.5, 4.5))
    axes = figure.subplots()
    axes.scatter(xy[:, 0], xy[:, 1], s=1, alpha=0.2, linewidths=0, color="tab:blue", rasterized=True)
    draw_maze(axes)
    if title is not None:
        axes.set_title(title, fontsize=10)
    figure.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    return path


def main(argv: list[str] | None = None) -> None:
    """``python -m sb3_latent.data.coverage BUFFER_DIR [--png PATH]``: print a dataset's coverage."""
    parser = ArgumentParser(description="Coverage of a pointmass-maze dataset (ExoRL layout).")
    parser.add_argument("dataset", help="a buffer folder of *.npz episodes")
    parser.add_argument("--png", default=None, help="also draw the visited positions here")
    args = parser.parse_args(argv)
    xy = positions(load_transitions(args.dataset))
    report = coverage_report(xy)
    shares = " / ".join(f"{name} {share:.3f}" for name, share in zip(ROOM_NAMES, report.room_shares, strict=False))
    print(f"{args.dataset}: {report.steps} steps, grid coverage {report.coverage:.3f}, rooms {shares}")
    if args.png:
        print(f"wrote {plot_positions(xy, args.png, title=args.dataset)}")


if __name__ == "__main__":
    run_cli(main)
