"""How many CPU threads armtrack's numeric libraries use, decided in one place.

torch, OpenCV and OpenMP each start a pool of one thread per core by default; on a shared or
loaded machine several such processes oversubscribe the cores and run many times slower. The
default here is the number of CPUs this process may run on (its affinity mask, so a container
or ``taskset`` limit is respected), lowered by ``OMP_NUM_THREADS`` when that is set.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Sequence
from typing import Any

__all__ = [
    "THREAD_ENV",
    "available_cpus",
    "cap_malloc_arenas",
    "default_threads",
    "preloaded_context",
    "set_threads",
]

#: Environment variables read by OpenMP, MKL, OpenBLAS and numexpr when their pools start.
THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")


def available_cpus() -> int:
    """CPUs this process may run on (``os.sched_getaffinity``; ``os.cpu_count`` elsewhere)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def default_threads() -> int:
    """:func:`available_cpus`, capped by a valid ``OMP_NUM_THREADS`` when the user set one."""
    n = available_cpus()
    env = os.environ.get("OMP_NUM_THREADS", "").strip()
    if env.isdigit() and int(env) > 0:
        n = min(n, int(env))
    return n


def set_threads(n: int | None = None, *, opencv: bool = False) -> int:
    """Use ``n`` threads (default :func:`default_threads`) in torch, OpenMP/BLAS and, with
    ``opencv``, OpenCV. Call it before the heavy work starts; returns the number used.

    Sets the :data:`THREAD_ENV` variables too, so processes started later inherit the cap.
    ``opencv=False`` keeps OpenCV unimported (``armtrack.limits`` never imports it).

    Raises:
        ValueError: ``n`` is not a positive integer.
    """
    if n is None:
        n = default_threads()
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"threads: expected a positive integer, got {n!r}")
    for k in THREAD_ENV:
        os.environ[k] = str(n)
    import torch

    torch.set_num_threads(n)
    with contextlib.suppress(RuntimeError):  # the inter-op pool can be sized once per process
        torch.set_num_interop_threads(n)
    if opencv or "cv2" in sys.modules:
        import cv2

        cv2.setNumThreads(n)
    return n


def preloaded_context(threads: int, preload: Sequence[str]) -> tuple[Any, bool]:
    """A multiprocessing context whose new processes start warm, and whether it forks.

    Where the platform has it, the ``forkserver`` start method, the fork server importing
    ``preload`` (module names) once with the :data:`THREAD_ENV` variables at ``threads``, so
    that each worker forked from it skips those imports (torch, OpenCV and open3d take seconds)
    and its BLAS pools start at that size; elsewhere ``spawn`` (each worker imports for itself).
    The fork server is one per process: a server already running keeps its modules and
    environment, so a worker should still call :func:`set_threads`. A forked worker's parent is
    the fork server, which exits when this process does.
    """
    import multiprocessing
    from multiprocessing import forkserver

    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn"), False
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(list(preload))
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    os.environ.update({k: str(int(threads)) for k in THREAD_ENV})
    try:
        forkserver.ensure_running()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return ctx, True


#: ``mallopt`` parameter of glibc's arena count (malloc.h ``M_ARENA_MAX``).
_M_ARENA_MAX = -8


def cap_malloc_arenas(n: int = 2) -> bool:
    """Let glibc's allocator use at most ``n`` arenas in this process, unless the user set
    ``MALLOC_ARENA_MAX``; returns whether the cap is in place (False off glibc).

    glibc gives each thread that allocates its own arena, up to 8 per core; a server whose
    thread pool handles large arrays then grows its resident memory arena by arena, for minutes
    (measured in the README's service load test). Call it before the threads start: arenas made
    earlier stay.
    """
    if os.environ.get("MALLOC_ARENA_MAX"):
        return True  # glibc read it at start-up
    if not sys.platform.startswith("linux"):
        return False
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None)
        return bool(libc.mallopt(_M_ARENA_MAX, int(n)))
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
