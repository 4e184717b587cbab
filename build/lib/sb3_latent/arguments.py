"""Type checks of the algorithms' constructor arguments.

Values often come from YAML files and ``-params`` on the rl-zoo3 command line, where a typo
gives a float (``gradient_steps:1.5``) or a string (``residual_critic:"'false'"``, which is
truthy). Without a check such a value either fails much later with an error that does not
name it, or is silently taken for something else.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def check_argument_types(
    owner: str,
    ints: dict[str, Any] | None = None,
    bools: dict[str, Any] | None = None,
    numbers: dict[str, Any] | None = None,
) -> None:
    """Raise a ``TypeError`` naming the first argument of the wrong type.

    :param owner: what takes the arguments (named in the message), e.g. ``"ReLA"``.
    :param ints: arguments that must be ints (not bools, not floats such as ``1.0``).
    :param bools: arguments that must be bools (not strings such as ``"false"``, nor 0 / 1).
    :param numbers: arguments that must be ints or floats (not bools, not strings such as ``"0.1"``).
    """
    for name, value in (ints or {}).items():
        if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)):
            raise TypeError(f"{owner}: {name} must be an int, got {value!r}")
    for name, value in (numbers or {}).items():
        if not isinstance(value, (int, float, np.integer, np.floating)) or isinstance(value, (bool, np.bool_)):
            raise TypeError(f"{owner}: {name} must be a number, got {value!r}")
    for name, value in (bools or {}).items():
        if not isinstance(value, (bool, np.bool_)):
            raise TypeError(f"{owner}: {name} must be a bool (true or false in YAML), got {value!r}")


def check_learning_rate(owner: str, rate: Any, progress_remaining: float) -> None:
    """Raise a ``ValueError`` if a learning-rate schedule gives a negative or non-finite rate
    (an optimiser would follow it: a negative rate climbs the loss).

    :param owner: the algorithm (named in the message).
    :param rate: the schedule's value at ``progress_remaining``.
    :param progress_remaining: SB3's progress, 1 at the start of ``learn`` and 0 at its end.
    """
    if not (isinstance(rate, (int, float, np.integer, np.floating)) and np.isfinite(rate) and rate >= 0):
        raise ValueError(
            f"{owner}: the learning-rate schedule gives {rate!r} at progress remaining {progress_remaining:.3f}: "
            "expected a finite rate >= 0"
        )


def check_seed(owner: str, seed: Any) -> None:
    """Raise a ``TypeError`` or ``ValueError`` unless ``seed`` is ``None`` or an int in [0, 2**32)
    (what numpy's and torch's generators take).

    :param owner: the algorithm (named in the message).
    :param seed: the seed.
    """
    if seed is None:
        return
    check_argument_types(owner, ints={"seed": seed})
    if not 0 <= seed < 2**32:
        raise ValueError(f"{owner}: seed={seed!r}: expected an int in [0, 2**32)")


def check_total_timesteps(owner: str, total_timesteps: Any) -> int:
    """``learn``'s ``total_timesteps`` as an int >= 0: a whole float such as ``1e4`` is taken as
    that int, anything else (``2.5``, the string ``"100"``, which would fail deep inside SB3) is
    a ``TypeError`` or ``ValueError``.

    :param owner: the algorithm (named in the message).
    :param total_timesteps: the argument.
    :return: it, as an int
    """
    if isinstance(total_timesteps, float | np.floating) and float(total_timesteps).is_integer():
        total_timesteps = int(total_timesteps)
    check_argument_types(owner, ints={"total_timesteps": total_timesteps})
    if total_timesteps < 0:
        raise ValueError(f"{owner}: total_timesteps={total_timesteps!r}: expected >= 0")
    return int(total_timesteps)
