"""Where batch tasks run: a local pool of worker processes, or Ray tasks.

Both backends take the same task function (:func:`armtrack.tracker.experiments.batch.execute_task`)
and return ``concurrent.futures.Future`` objects, so the scheduler does not care which runs it.

Local workers never outlive the batch: each one asks the kernel to kill it when its parent dies
(``prctl(PR_SET_PDEATHSIG)`` on Linux) and also watches its parent's pid from a thread (every
platform), and :meth:`LocalBackend.close` with ``cancel`` terminates the workers instead of
letting them finish. Workers ignore Ctrl-C: the batch process stops them itself.

A worker that dies breaks the whole local pool; :meth:`LocalBackend.dead_workers` then names the
workers that died on their own (pid → exit code), as opposed to those the pool terminated after,
so the batch can tell which task's worker died.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from pathlib import Path
from typing import Any

from armtrack.errors import ArmtrackError
from armtrack.threads import THREAD_ENV
from armtrack.tracker.experiments.experiment import Task

__all__ = ["BACKENDS", "BatchError", "LocalBackend", "RayBackend", "die_with_parent", "init_worker"]

log = logging.getLogger(__name__)

BACKENDS = ("local", "ray")

#: ``prctl`` option: the signal this process gets when its parent (thread) exits (linux/prctl.h).
PR_SET_PDEATHSIG = 1
#: Seconds between the parent checks of the watcher thread.
PARENT_POLL_S = 0.5

TaskFn = Callable[[dict[str, Any], str, int, int], dict[str, Any]]


class BatchError(ArmtrackError, RuntimeError):
    """A batch that cannot start (RUNS folder locked or unusable, Ray missing or unreachable)."""


def _running(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    with contextlib.suppress(OSError, IndexError):  # Linux: a killed, unreaped process is 'Z'
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    return True


def _gone(parent_pid: int, forked: bool) -> bool:
    return not _running(parent_pid) if forked else os.getppid() != parent_pid


def _watch_parent(parent_pid: int, forked: bool) -> None:
    while True:
        time.sleep(PARENT_POLL_S)
        if _gone(parent_pid, forked):  # the batch process is gone
            os._exit(1)


def die_with_parent(parent_pid: int, *, forked: bool = False) -> None:
    """Make this process exit as soon as the batch process ``parent_pid`` dies.

    Its parent (``forked=False``): on Linux the kernel sends SIGKILL at the parent's death
    (``PR_SET_PDEATHSIG``); everywhere, a daemon thread polls ``os.getppid()`` as a fallback.
    A worker forked by a fork server (``forked=True``) has the fork server for its parent, and
    the fork server lives as long as any of its children do, so the thread polls the batch
    process by pid instead. Exits at once when it is already gone.
    """
    if sys.platform.startswith("linux") and not forked:
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    if _gone(parent_pid, forked):  # died before the request above was in place
        os._exit(1)
    threading.Thread(
        target=_watch_parent,
        args=(parent_pid, forked),
        name="armtrack-parent-watch",
        daemon=True,
    ).start()


def init_worker(threads: int, parent_pid: int, forked: bool = False) -> None:
    """Process-pool initializer: cap the threads before torch / OpenCV start their pools, tie the
    worker's life to the batch process (``forked``: a worker of a fork server, whose torch and
    OpenCV are imported already), and leave Ctrl-C to the batch process."""
    for k in THREAD_ENV:
        os.environ[k] = str(threads)
    if forked:  # torch and OpenCV are imported already (preloaded): size their pools now
        from armtrack.threads import set_threads

        set_threads(threads, opencv=True)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent(parent_pid, forked=forked)


#: What each batch worker imports anyway, imported once by the fork server instead.
_PRELOAD = (
    "torch",
    "cv2",
    "open3d",
    "armtrack.tracker.experiments.runners",
    "armtrack.tracker.stages.upper_track",
    "armtrack.tracker.fitting.upper_track",
)


class LocalBackend:
    """A pool of worker processes (``concurrent.futures``), forked from a fork server that has
    imported the heavy modules once where the platform allows, spawned elsewhere
    (:func:`armtrack.threads.preloaded_context`)."""

    name = "local"
    crash_kills_all = True  # a dead worker breaks the whole pool

    def __init__(self, workers: int, threads: int, fn: TaskFn) -> None:
        self.workers, self.threads, self._fn = workers, threads, fn
        self._pool = self._new_pool()
        self._dead: dict[int, int] = {}

    def _new_pool(self) -> Any:
        from concurrent.futures import ProcessPoolExecutor

        from armtrack.threads import preloaded_context

        ctx, forked = preloaded_context(self.threads, _PRELOAD)
        return ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=ctx,
            initializer=init_worker,
            initargs=(self.threads, os.getpid(), forked),
        )

    def submit(self, task: Task, runs: Path, attempt: int) -> Future:
        return self._pool.submit(self._fn, task.to_dict(), str(runs), self.threads, attempt)

    def is_crash(self, err: BaseException) -> bool:
        from concurrent.futures.process import BrokenProcessPool

        if isinstance(err, BrokenProcessPool):
            procs = dict(getattr(self._pool, "_processes", None) or {})
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new_pool()
            self._dead = _died_on_their_own(procs)
            return True
        return False

    def dead_workers(self) -> dict[int, int]:
        """Pid → exit code of the workers of the last broken pool that died on their own (not
        terminated by the pool afterwards): the ones whose task killed them."""
        return dict(self._dead)

    def worker_pids(self) -> list[int]:
        """Pids of the live worker processes."""
        procs = getattr(self._pool, "_processes", None) or {}
        return [p.pid for p in list(procs.values()) if p.is_alive()]

    def close(self, cancel: bool = False) -> None:
        """Wait for the pool to finish, or (``cancel``) drop what has not started and terminate
        the workers (their partial folders are removed by the next run)."""
        if not cancel:
            self._pool.shutdown(wait=True)
            return
        procs = list((getattr(self._pool, "_processes", None) or {}).values())
        self._pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            with contextlib.suppress(OSError, ValueError):
                p.terminate()
        deadline = time.monotonic() + 5.0
        for p in procs:
            with contextlib.suppress(OSError, ValueError, AssertionError):
                p.join(max(0.0, deadline - time.monotonic()))
                if p.is_alive():
                    p.kill()
                    p.join(1.0)


def _died_on_their_own(procs: dict[int, Any], timeout_s: float = 5.0) -> dict[int, int]:
    """Pid → exit code of the processes of a broken pool that did not end by the pool's
    SIGTERM; waits (up to ``timeout_s``) for the pool to finish terminating the others."""
    deadline = time.monotonic() + timeout_s
    for p in procs.values():
        with contextlib.suppress(OSError, ValueError, AssertionError):
            p.join(max(0.0, deadline - time.monotonic()))
    codes = {pid: p.exitcode for pid, p in procs.items()}
    while None in codes.values() and time.monotonic() < deadline:  # reaped by the pool's thread
        time.sleep(0.02)
        codes = {pid: p.exitcode for pid, p in procs.items()}
    return {pid: int(c) for pid, c in codes.items() if c is not None and c != -int(signal.SIGTERM)}


class RayBackend:
    """Ray tasks (``num_cpus=threads`` each) on a cluster, or on a local one started here."""

    name = "ray"
    crash_kills_all = False

    def __init__(self, workers: int, threads: int, address: str | None, fn: TaskFn) -> None:
        try:
            import ray
        except ImportError:
            raise BatchError(
                "--backend ray needs the 'ray' package (pip install 'ray==2.61.0')"
            ) from None
        self.threads = threads
        env = {k: str(threads) for k in THREAD_ENV}
        kwargs: dict[str, Any] = {
            "include_dashboard": False,
            "log_to_driver": False,
            "runtime_env": {"env_vars": env},
            "ignore_reinit_error": True,
        }
        if address is None:
            kwargs["num_cpus"] = workers * threads
        try:
            ray.init(address=address, **kwargs)
        except (ConnectionError, RuntimeError, ValueError) as err:
            raise BatchError(
                f"cannot connect to the Ray cluster at {address!r}: {err}; start one with "
                "'ray start --head' or omit --address for a local one"
            ) from None
        self._ray = ray
        self._remote = ray.remote(num_cpus=threads, max_retries=0)(fn)
        self.workers = max(1, int(ray.cluster_resources().get("CPU", workers)) // threads)

    def submit(self, task: Task, runs: Path, attempt: int) -> Future:
        ref = self._remote.remote(task.to_dict(), str(runs), self.threads, attempt)
        return ref.future()

    def is_crash(self, err: BaseException) -> bool:
        exc = self._ray.exceptions
        return isinstance(err, exc.WorkerCrashedError | exc.NodeDiedError | exc.RayTaskError)

    def close(self, cancel: bool = False) -> None:
        self._ray.shutdown()
