"""Helpers of the fuzz tests: the per-case time limit and the read check (tests/fuzz/conftest.py
puts this folder on ``sys.path``; pytest's importlib mode does not)."""

from __future__ import annotations

import contextlib
import faulthandler
import os
import signal
from collections.abc import Callable, Iterator
from pathlib import Path

from armtrack.errors import InputError

#: Whether the long profile runs: seeds are then the whole real files, not their first lines.
LONG = os.environ.get("HYPOTHESIS_PROFILE") == "fuzz"

#: Seconds one read may take before it counts as a hang.
TIME_LIMIT_S = 5

REPO = Path(__file__).resolve().parents[2]
REALDATA = REPO.parent / "shared" / "realdata"


class Hang(Exception):
    """A reader ran past :data:`TIME_LIMIT_S` (a bug: a reader must finish or raise)."""


@contextlib.contextmanager
def time_limit(seconds: float = TIME_LIMIT_S) -> Iterator[None]:
    """Raise :class:`Hang` in the main thread after ``seconds``; a hang inside C code (where no
    Python signal handler runs) ends the process after ``4 × seconds`` with a traceback instead
    of stalling CI."""

    def _on_alarm(signum: int, frame: object) -> None:
        raise Hang(f"ran past the {seconds} s time limit")

    old = signal.signal(signal.SIGALRM, _on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    faulthandler.dump_traceback_later(4 * seconds, exit=True)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
        faulthandler.cancel_dump_traceback_later()


def check_read(
    read: Callable[[Path], object],
    path: Path,
    errors: type[BaseException] | tuple[type[BaseException], ...] = InputError,
) -> object | None:
    """Run ``read(path)`` under the time limit: it returns data, or raises one of ``errors``
    whose message names the file; no file may appear or vanish in ``path``'s folder. With
    ``FUZZ_KEEP_INPUT=FILE`` each input is first copied to FILE, so the case that ended the
    process (a hang in C code) can be replayed.

    Returns:
        what ``read`` returned, or ``None`` when it raised one of ``errors``.
    """
    folder = path.parent
    keep = os.environ.get("FUZZ_KEEP_INPUT")  # a file: each input is copied there before its read
    if keep:
        Path(keep).write_bytes(path.read_bytes())
    before = sorted(p.name for p in folder.rglob("*"))
    try:
        with time_limit():
            out = read(path)
    except errors as err:
        msg = str(err)
        assert path.name in msg, f"the error does not name the file {path.name}: {msg!r}"
        out = None
    after = sorted(p.name for p in folder.rglob("*"))
    assert after == before, f"the read left files behind: {sorted(set(after) ^ set(before))}"
    return out
