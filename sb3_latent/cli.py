"""What every command-line entry point of the package shares: bad input ends in one clear line.

A CLI builds its parser with :class:`ArgumentParser` and its module ends with
``run_cli(main)``. A bad argument, file or number then prints ``<prog>: error: <message>``
on one line of stderr and exits with status 2 (argparse's own status for a bad argument),
instead of a usage block or a traceback; ``--debug`` keeps the traceback. ``main`` itself,
called from Python, raises as before. :func:`unused_name` names a file that a command moves
aside (an earlier log or report) so that it never replaces another.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

#: What counts as bad input (a ``CheckpointError`` or ``DatasetError`` is a ``ValueError``; a
#: ``FloatingPointError`` is a run stopped on non-finite numbers). Other exceptions are bugs:
#: they keep their traceback.
BAD_INPUT_ERRORS = (ValueError, TypeError, OSError, ArithmeticError)

#: The flag that keeps the traceback.
DEBUG_FLAG = "--debug"


def split_debug_flag(argv: list[str]) -> tuple[list[str], bool]:
    """``argv`` without ``--debug``, and whether it was there."""
    return [arg for arg in argv if arg != DEBUG_FLAG], DEBUG_FLAG in argv


def exit_on_bad_input(run: Callable[[], Any], prog: str, debug: bool) -> Any:
    """``run()``; a bad-input exception (:data:`BAD_INPUT_ERRORS`) or a ``SystemExit`` with a
    message becomes that message on one line of stderr and exit status 2, unless ``debug``.

    :param run: the work of the command.
    :param prog: the command's name, which starts the error line.
    :param debug: let exceptions through with their tracebacks.
    """
    hint = ""
    try:
        return run()
    except SystemExit as error:
        if debug or error.code is None or isinstance(error.code, int):
            raise
        message = str(error.code)
    except BAD_INPUT_ERRORS as error:
        if debug:
            raise
        message, hint = str(error) or type(error).__name__, f" (add {DEBUG_FLAG} for the traceback)"
    first, *rest = message.strip().splitlines() or [""]
    print(f"{prog}: error: {first}{' ...' if rest else ''}{hint}", file=sys.stderr)
    raise SystemExit(2)


def run_cli(main: Callable[[list[str]], Any], argv: list[str] | None = None) -> Any:
    """Run ``main(argv)`` (``argv`` default ``sys.argv[1:]``) as a command: see the module docstring."""
    argv, debug = split_debug_flag(list(sys.argv[1:] if argv is None else argv))
    return exit_on_bad_input(lambda: main(argv), command_name(), debug)


def command_name() -> str:
    """The running command: the module of ``python -m MODULE`` (a package's name, not its
    ``__main__`` module's), else the script's file name."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    if spec is not None and spec.name:
        return spec.name.removesuffix(".__main__")
    return os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else "sb3_latent"


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser as the package's commands use it: named after the running command
    (:func:`command_name`), ``--debug`` (handled by :func:`run_cli`) listed in ``--help``, and a
    bad argument reported on one line (argparse prints the whole usage first), exit status 2."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("prog", command_name())
        super().__init__(*args, **kwargs)
        self.add_argument(DEBUG_FLAG, action="store_true", help="on an error, show the traceback instead of one line")

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def int_at_least(low: int) -> Callable[[str], int]:
    """An argparse ``type``: an int >= ``low``, else argparse's own error naming the flag."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an int, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"expected an int >= {low}, got {value}")
        return value

    parse.__name__ = f"int >= {low}"
    return parse


def unused_name(path: Path) -> Path:
    """``path``, or ``<stem>_2<suffix>``, ``_3``, ... if taken: a log moved aside never replaces another."""
    candidate, n = path, 1
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.stem}_{n}{path.suffix}")
    return candidate
