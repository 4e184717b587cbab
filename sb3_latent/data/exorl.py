"""Read and write reward-free datasets in the ExoRL layout.

The layout is ``<root>/<domain>/<explorer>/buffer/*.npz``: one episode a file, named
``<timestamp>_<idx>_<len>.npz``, holding the arrays ``observation``, ``action``, ``reward``,
``discount`` and ``physics``. Each array has ``T + 1`` rows (``T = len``); row 0 is a dummy
first step whose action is zero. Transition ``i`` (``1 <= i <= T``) is
``(observation[i - 1], action[i], observation[i], discount[i])`` and ``physics[i]`` is the
physics state at ``observation[i]``. Stored rewards are not to be trusted: relabel from
``physics`` (:func:`sb3_latent.envs.relabel`).

Files are always read with ``allow_pickle=False``. Anything that does not fit the layout
raises :class:`DatasetError` naming the file and what is wrong: nothing is skipped. A
non-finite value, a discount outside [0, 1] and an action outside [-1, 1] are such errors; a
finite value beyond :data:`OUTLIER_MAGNITUDE` (no state of the 19 tasks comes near it) is
loaded with a warning that names the file, the key and the row.
"""

import datetime
import os
import re
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "EPISODE_KEYS",
    "OUTLIER_MAGNITUDE",
    "DatasetError",
    "DatasetNotFoundError",
    "Episode",
    "Transitions",
    "buffer_dir",
    "episode_files",
    "exorl_domain",
    "load_transitions",
    "parse_episode_name",
    "read_episode",
    "write_episode",
]

EPISODE_KEYS = ("observation", "action", "reward", "discount", "physics")

#: Magnitude beyond which a finite observation, action or physics entry is an outlier: one
#: such entry is enough to make a model's losses overflow.
OUTLIER_MAGNITUDE = 1e6

#: The range of a stored discount (1 goes on, 0 ends the episode).
DISCOUNT_RANGE = (0.0, 1.0)
#: The range of a stored action: the action space of every env of this package (DMC and HumEnv).
ACTION_RANGE = (-1.0, 1.0)

# Our domain names that ExoRL spells differently.
_EXORL_DOMAINS = {"pointmass_maze": "point_mass_maze"}

_NAME_RE = re.compile(r"^(?P<timestamp>.+)_(?P<idx>\d+)_(?P<len>\d+)\.npz$")


class DatasetError(ValueError):
    """A dataset file or directory does not follow the ExoRL layout."""


class DatasetNotFoundError(DatasetError, FileNotFoundError):
    """A dataset directory is missing or holds no episode."""


def exorl_domain(domain: str) -> str:
    """
    ExoRL's name for one of our domains (``pointmass_maze`` is ``point_mass_maze`` there).

    :param domain: our domain name (ExoRL names are returned unchanged)
    :return: the directory name ExoRL uses for it
    """
    return _EXORL_DOMAINS.get(domain, domain)


def buffer_dir(root: str | os.PathLike, domain: str, explorer: str) -> Path:
    """
    The directory that holds a dataset's episodes: ``<root>/<exorl domain>/<explorer>/buffer``.

    :param root: dataset root
    :param domain: domain, ours or ExoRL's spelling
    :param explorer: explorer name (``rnd``, ``proto``, ``hold``, ...)
    :return: the buffer directory (not checked for existence)
    """
    return Path(root) / exorl_domain(domain) / explorer / "buffer"


@dataclass
class Episode:
    """
    One episode in ExoRL layout: every array has ``T + 1`` rows, row 0 being the dummy first step.

    :param observation: observations, shape ``(T + 1, obs_dim)``
    :param action: actions, shape ``(T + 1, action_dim)``; row 0 is zero
    :param reward: rewards, shape ``(T + 1,)``
    :param discount: discounts, shape ``(T + 1,)``
    :param physics: physics states, shape ``(T + 1, state_dim)``
    """

    observation: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    discount: np.ndarray
    physics: np.ndarray

    @property
    def length(self) -> int:
        """Number of transitions ``T`` (one less than the number of rows)."""
        return len(self.action) - 1


@dataclass
class Transitions:
    """
    Transitions of a dataset, one row each, aligned across fields.

    :param observation: observation before the action, ``(N, obs_dim)`` float32
    :param action: action taken, ``(N, action_dim)`` float32
    :param next_observation: observation after the action, ``(N, obs_dim)`` float32
    :param discount: discount of the transition, ``(N,)`` float32
    :param physics: physics state before the action, ``(N, state_dim)`` float64
    :param next_physics: physics state after the action, ``(N, state_dim)`` float64
    :param steps_left: transitions after this one in its episode, ``(N,)`` int64 (0 on an
        episode's last transition): the rows of an episode are consecutive, so row ``i + k``
        for ``k <= steps_left[i]`` is ``k`` steps later in the same trajectory
    """

    observation: np.ndarray
    action: np.ndarray
    next_observation: np.ndarray
    discount: np.ndarray
    physics: np.ndarray
    next_physics: np.ndarray
    steps_left: np.ndarray

    def __len__(self) -> int:
        return len(self.action)


def _check_episode(episode: Episode, where: str, expected_length: int | None = None) -> Episode:
    """
    Check an episode's shapes and values and return it with canonical dtypes and shapes.

    :param episode: the episode to check
    :param where: what to name in error messages (a file path)
    :param expected_length: the number of transitions the file name announces, if any
    :return: the episode, with float32 arrays (float64 physics) and flat reward and discount
    """
    arrays = {}
    for key in EPISODE_KEYS:
        value = np.asarray(getattr(episode, key))
        if value.dtype.kind not in "fiub":
            raise DatasetError(f"{where}: '{key}' has dtype {value.dtype}, expected numbers")
        if key in ("reward", "discount"):
            if value.ndim == 2 and value.shape[1] == 1:
                value = value[:, 0]
            if value.ndim != 1:
                raise DatasetError(f"{where}: '{key}' has shape {value.shape}, expected (T + 1,) or (T + 1, 1)")
        elif value.ndim != 2:
            raise DatasetError(f"{where}: '{key}' has shape {value.shape}, expected (T + 1, dim)")
        arrays[key] = value.astype(np.float64 if key == "physics" else np.float32, copy=False)

    rows = {key: len(value) for key, value in arrays.items()}
    if len(set(rows.values())) != 1:
        raise DatasetError(f"{where}: the arrays do not line up, rows per key: {rows}")
    n_rows = rows["action"]
    if n_rows < 2:
        raise DatasetError(f"{where}: {n_rows} row(s), an episode needs the dummy first row and at least one step")
    if expected_length is not None and n_rows - 1 != expected_length:
        raise DatasetError(
            f"{where}: the name says {expected_length} steps but the arrays have {n_rows} rows "
            f"({n_rows - 1} steps; an episode of T steps has T + 1 rows)"
        )
    if np.any(arrays["action"][0] != 0):
        raise DatasetError(f"{where}: row 0 of 'action' is {arrays['action'][0]}, expected the dummy zero action")
    for key, value in arrays.items():
        if not np.all(np.isfinite(value)):
            bad_row = int(np.argmax(~np.isfinite(value.reshape(n_rows, -1)).all(axis=1)))
            raise DatasetError(f"{where}: '{key}' holds non-finite values (first at row {bad_row})")
    for key, (low, high), meaning in (
        ("discount", DISCOUNT_RANGE, "a discount"),
        ("action", ACTION_RANGE, "the action space of every env of this package"),
    ):
        outside = ((arrays[key] < low) | (arrays[key] > high)).reshape(n_rows, -1).any(axis=1)
        if outside.any():
            row = int(np.argmax(outside))
            raise DatasetError(
                f"{where}: '{key}' row {row} holds {arrays[key][row]}, outside [{low:g}, {high:g}] ({meaning})"
                + (f" and {int(outside.sum()) - 1} more row(s)" if outside.sum() > 1 else "")
            )
    return Episode(**arrays)


def write_episode(
    directory: str | os.PathLike,
    episode: Episode,
    idx: int,
    timestamp: str | None = None,
) -> Path:
    """
    Write one episode as ``<directory>/<timestamp>_<idx>_<len>.npz`` (compressed).

    The file is written under a temporary name and then linked into place, so a reader never
    sees a half-written episode and an existing file is never overwritten.

    :param directory: the buffer directory (created if missing)
    :param episode: the episode, ``T + 1`` rows per array, row 0 with a zero action
    :param idx: the episode's index in the dataset
    :param timestamp: the file name's timestamp; default: now, as ``%Y%m%dT%H%M%S``
    :return: the path written
    :raises FileExistsError: if a file of that name already exists
    """
    directory = Path(directory)
    if timestamp is None:
        timestamp = datetime.datetime.now().strftime("%Y%m%dT%H%M%S")
    path = directory / f"{timestamp}_{idx}_{episode.length}.npz"
    episode = _check_episode(episode, where=str(path))
    directory.mkdir(parents=True, exist_ok=True)
    tmp_path = directory / f".{path.name}.{os.getpid()}.tmp"
    with open(tmp_path, "wb") as file:
        np.savez_compressed(file, **{key: getattr(episode, key) for key in EPISODE_KEYS})
    try:
        os.link(tmp_path, path)
    finally:
        tmp_path.unlink()
    return path


def parse_episode_name(path: str | os.PathLike) -> tuple[int, int]:
    """
    The index and length an episode file's name ``<timestamp>_<idx>_<len>.npz`` announces.

    :param path: an episode file
    :return: ``(idx, len)``
    :raises DatasetError: if the name does not follow the layout
    """
    path = Path(path)
    match = _NAME_RE.match(path.name)
    if match is None:
        raise DatasetError(f"{path}: the name does not follow '<timestamp>_<idx>_<len>.npz'")
    return int(match["idx"]), int(match["len"])


def read_episode(path: str | os.PathLike) -> Episode:
    """
    Read and check one episode file.

    :param path: a ``<timestamp>_<idx>_<len>.npz`` file
    :return: the episode (float32 arrays, float64 physics, flat reward and discount)
    :raises DatasetError: if the file is unreadable, lacks a key, or its rows do not line up
    """
    path = Path(path)
    _, length = parse_episode_name(path)
    arrays = {}
    if path.is_file() and not zipfile.is_zipfile(path):
        # np.load would take any other file for a pickle and say so, which misleads.
        raise DatasetError(f"{path}: not a readable npz archive (no zip structure: truncated, or another kind of file)")
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = [key for key in EPISODE_KEYS if key not in npz.files]
            if missing:
                raise DatasetError(f"{path}: missing key(s) {missing}; it has {sorted(npz.files)}")
            for key in EPISODE_KEYS:
                arrays[key] = npz[key]
    except DatasetError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
        raise DatasetError(f"{path}: cannot be read as an npz archive ({type(error).__name__}: {error})") from error
    return _check_episode(Episode(**arrays), where=str(path), expected_length=length)


def episode_files(directory: str | os.PathLike) -> list[Path]:
    """
    The episode files of a buffer directory, in index order.

    :param directory: a buffer directory
    :return: its ``*.npz`` files sorted by the index in their names
    :raises DatasetNotFoundError: if the directory is missing
    :raises DatasetError: if a name does not follow the layout or two files share an index
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise DatasetNotFoundError(f"{directory}: no such dataset directory")
    files = sorted(directory.glob("*.npz"), key=lambda path: (parse_episode_name(path)[0], path.name))
    seen: dict[int, Path] = {}
    for path in files:
        idx = parse_episode_name(path)[0]
        if idx in seen:
            raise DatasetError(f"{path}: episode index {idx} is also used by {seen[idx].name}")
        seen[idx] = path
    return files


def load_transitions(
    path: str | os.PathLike,
    domain: str | None = None,
    explorer: str | None = None,
    max_episodes: int | None = None,
) -> Transitions:
    """
    Load the transitions of an ExoRL-format dataset.

    :param path: a buffer directory holding the ``*.npz`` episodes, or, with ``domain`` and
        ``explorer``, the dataset root above ``<domain>/<explorer>/buffer``
    :param domain: domain name (ours or ExoRL's); only with ``explorer``
    :param explorer: explorer name; only with ``domain``
    :param max_episodes: load only the first episodes (by index); default: all
    :return: the transitions of all episodes loaded, concatenated in index order
    :raises DatasetNotFoundError: if the directory is missing or holds no episode
    :raises DatasetError: if any file is unreadable or does not follow the layout, or the
        episodes disagree on array widths
    """
    if (domain is None) != (explorer is None):
        raise ValueError(f"Pass both domain and explorer or neither (got domain={domain!r}, explorer={explorer!r})")
    directory = Path(path) if domain is None else buffer_dir(path, domain, explorer)  # type: ignore[arg-type]
    if max_episodes is not None and max_episodes < 1:
        raise ValueError(f"max_episodes must be at least 1, got {max_episodes}")
    files = episode_files(directory)
    if not files:
        raise DatasetNotFoundError(f"{directory}: no '*.npz' episode in this directory")
    files = files[:max_episodes]

    parts: dict[str, list[np.ndarray]] = {field: [] for field in Transitions.__dataclass_fields__}
    widths: tuple[int, ...] | None = None
    outliers: list[str] = []
    for file in files:
        episode = read_episode(file)
        for key in ("observation", "action", "physics"):
            big = (np.abs(getattr(episode, key)) > OUTLIER_MAGNITUDE).any(axis=1)
            if big.any():
                more = f" (and {int(big.sum()) - 1} more)" if big.sum() > 1 else ""
                outliers.append(f"{file.name}: '{key}' row {int(np.argmax(big))}{more}")
        episode_widths = (episode.observation.shape[1], episode.action.shape[1], episode.physics.shape[1])
        if widths is None:
            widths, first = episode_widths, file
        elif episode_widths != widths:
            raise DatasetError(
                f"{file}: (observation, action, physics) widths {episode_widths} differ from {widths} in {first.name}"
            )
        parts["observation"].append(episode.observation[:-1])
        parts["action"].append(episode.action[1:])
        parts["next_observation"].append(episode.observation[1:])
        parts["discount"].append(episode.discount[1:])
        parts["physics"].append(episode.physics[:-1])
        parts["next_physics"].append(episode.physics[1:])
        parts["steps_left"].append(np.arange(episode.length - 1, -1, -1, dtype=np.int64))
    if outliers:
        warnings.warn(
            f"{directory}: entries beyond {OUTLIER_MAGNITUDE:g} in magnitude, likely broken data that can make "
            f"training diverge, in {len(outliers)} place(s): {'; '.join(outliers[:5])}",
            stacklevel=2,
        )
    return Transitions(**{field: np.concatenate(arrays) for field, arrays in parts.items()})
