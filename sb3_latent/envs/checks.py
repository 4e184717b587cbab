"""The checks of what an env is given, shared by every env of the package: physics states,
actions, numbers of copies and seeds of vector envs. Each refuses bad input with a ``ValueError``
naming it."""

from typing import Any

import numpy as np

#: MuJoCo's ``mjMAXVAL``: a position or velocity beyond it is a diverged simulation, which MuJoCo resets.
MAX_STATE_VALUE = 1e10


def _real_array(value: Any, what: str) -> np.ndarray:
    """``value`` as a float64 array; anything but real numbers (strings, complex numbers, objects) is a ``ValueError``."""
    array = np.asarray(value)
    if array.dtype.kind not in "biuf":
        raise ValueError(f"{what} must hold real numbers, got an array of dtype {array.dtype}")
    return array.astype(np.float64)


def check_state(state: np.ndarray, size: int) -> np.ndarray:
    """
    Validate one physics state: its size, and every entry finite and within MuJoCo's
    :data:`MAX_STATE_VALUE`.

    :param state: the state, shape ``[size]``
    :param size: the expected size
    :return: the state as a float64 array
    """
    state = _real_array(state, "physics state")
    if state.shape != (size,):
        raise ValueError(f"Expected a physics state of shape ({size},), got shape {state.shape}")
    if not np.isfinite(state).all():
        raise ValueError(f"physics state holds non-finite entries, at indices {np.flatnonzero(~np.isfinite(state)).tolist()}")
    if (np.abs(state) > MAX_STATE_VALUE).any():
        raise ValueError(
            f"physics state holds entries beyond MuJoCo's limit of {MAX_STATE_VALUE:g} (a diverged simulation), "
            f"at indices {np.flatnonzero(np.abs(state) > MAX_STATE_VALUE).tolist()}"
        )
    return state


def check_action(action: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """
    Validate an env action (one, or a batch of them).

    :param action: the action
    :param shape: the expected shape
    :return: the action as a float64 array
    """
    action = _real_array(action, "action")
    if action.shape != shape:
        raise ValueError(f"action has shape {action.shape}, expected {shape}")
    if not np.isfinite(action).all():
        raise ValueError(f"action holds non-finite entries, at indices {np.argwhere(~np.isfinite(action)).tolist()}")
    return action


def is_integer(value: Any) -> bool:
    """Whether ``value`` is a Python or numpy integer (not a bool)."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


def check_num_envs(num_envs: Any) -> int:
    """
    Validate a vector env's number of copies.

    :param num_envs: the number of copies
    :return: it, as an int
    """
    if not is_integer(num_envs) or num_envs < 1:
        raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
    return int(num_envs)


def copy_seeds(seed: Any, num_envs: int) -> list[int | None]:
    """
    The seed of each copy of a vector env: ``seed + i`` for copy ``i`` of one integer seed, or
    one per copy from a list (``None`` leaves that copy's generator as it is).

    :param seed: ``None``, a non-negative integer or a list of ``num_envs`` of them (or ``None``)
    :param num_envs: the number of copies
    :return: ``num_envs`` seeds
    """
    if seed is None:
        return [None] * num_envs
    if is_integer(seed):
        seeds = [int(seed) + i for i in range(num_envs)]
    elif isinstance(seed, list | tuple | np.ndarray):
        seeds = list(seed)
    else:
        raise ValueError(f"seed must be an integer, a list of {num_envs} integers or None, got {seed!r}")
    if len(seeds) != num_envs:
        raise ValueError(f"Expected {num_envs} seeds, got {len(seeds)}")
    if not all(value is None or (is_integer(value) and value >= 0) for value in seeds):
        raise ValueError(f"seeds must be non-negative integers or None, got {seeds!r}")
    return [None if value is None else int(value) for value in seeds]
