"""What every ``armtrack`` command shares: one-line errors, consoles, a spinner, threads.

Library code raises :class:`armtrack.errors.ArmtrackError` (or a ``ValueError`` from an input
check); a command wraps its body in :func:`user_errors`, which prints ``error: …`` on one line of
stderr and exits with status 2. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Annotated, NoReturn

import typer

from armtrack.errors import ArmtrackError

__all__ = ["ThreadsOption", "apply_threads", "fail", "status", "stderr", "stdout", "user_errors"]

#: The ``--threads`` option of every command that computes (default: the CPUs this process
#: may use, capped by ``OMP_NUM_THREADS``; see :mod:`armtrack.threads`).
ThreadsOption = Annotated[
    int | None,
    typer.Option(
        "--threads",
        min=1,
        help="CPU threads for torch/OpenCV (default: the CPUs this process may use, "
        "or OMP_NUM_THREADS if lower).",
    ),
]


def stderr():
    """A rich console on stderr (no markup guessing, long lines kept whole)."""
    from rich.console import Console

    return Console(stderr=True, soft_wrap=True, highlight=False)


def stdout():
    """A rich console on stdout."""
    from rich.console import Console

    return Console(soft_wrap=True, highlight=False)


def fail(message: str) -> NoReturn:
    """Print ``error: message`` (one red line on stderr) and exit with status 2."""
    from rich.text import Text

    line = " ".join(str(message).split())  # one line, whatever the message holds
    stderr().print(Text(f"error: {line}", style="bold red"))
    raise typer.Exit(2)


@contextlib.contextmanager
def user_errors() -> Iterator[None]:
    """Turn the expected user mistakes into :func:`fail`; other exceptions keep their traceback.

    Expected: every :class:`~armtrack.errors.ArmtrackError`, every other ``ValueError`` (the
    library's input checks), and files that are missing, are folders, or cannot be read or
    written for permission reasons.
    """
    try:
        yield
    except (
        ArmtrackError,
        ValueError,
        FileNotFoundError,
        IsADirectoryError,
        NotADirectoryError,
        PermissionError,
    ) as err:
        fail(str(err) or type(err).__name__)


@contextlib.contextmanager
def status(message: str) -> Iterator[None]:
    """A spinner on stderr while a step runs (invisible when stderr is not a terminal)."""
    with stderr().status(message):
        yield


def apply_threads(threads: int | None, *, opencv: bool = False) -> int:
    """Apply a command's ``--threads`` value (``None``: the default); returns the count used."""
    from armtrack.threads import set_threads

    return set_threads(threads, opencv=opencv)
