"""Tracking sessions fitted in worker processes, so that fits do not slow the limit checks.

A fit is CPU-bound torch work of tens to hundreds of milliseconds; run in the server's own
process it competes with the request handlers for the GIL and the cores, and a limit check's
latency becomes that of the fits around it. :class:`FitPool` starts ``n`` worker processes
(forked from a server that has imported torch and the tracker once), each with one torch
thread and a lower CPU priority, so that the latency-critical handlers win the cores: on Linux
the idle scheduling class (``SCHED_IDLE``: a worker runs only when no normal process wants the
core), elsewhere or with ``idle=False`` ``os.nice``. Each session is built in, and pinned to, one worker, where its tracker state lives; the
server keeps a :class:`RemoteSession` with what the routes need (frame numbers, last pose).

Each worker takes one request at a time, in order (a FIFO per worker, sent by one thread of the
server): a session's ``drop`` after its running fit, a ``stop`` after every queued fit. A worker
that dies is restarted; its sessions' state is lost, so they answer 410 from then on (and the
request in flight 503), and new sessions go to the new worker.
"""

from __future__ import annotations

import asyncio
import logging
import os
import pickle
import queue
import threading
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

from armtrack.threads import preloaded_context
from armtrack.tracker.service.parse import ServiceError

__all__ = ["FitPool", "RemoteSession", "WorkerLost"]

log = logging.getLogger(__name__)

_START_TIMEOUT_S = 120.0  # a worker's start-up: importing torch and the tracker, unpickling models
_STOP = ("stop",)
_WATCH_S = 0.25  # an idle worker's liveness is checked this often


class WorkerLost(ServiceError):
    """The worker process of a session stopped (killed, crashed): its state is gone (503)."""


# ------------------------------------------------------------------------- the worker process
class _RemoteBudget:
    """The worker's side of :class:`armtrack.tracker.service.budget.FitBudget`: asks the server
    whether the finished fit may commit (the server's budget decides, so a frame answered 504
    never changes the session)."""

    def __init__(self, conn: Any) -> None:
        self.conn = conn

    def commit(self) -> bool:
        self.conn.send(("ready",))
        return bool(self.conn.recv())


def _meta(s: Any) -> dict[str, Any]:
    from armtrack.config import config_to_dict

    return {
        "id": s.id,
        "cameras": list(s.cameras),
        "rig_cameras": len(s.rig.names) if s.rig is not None else 0,
        "limits": s.limits_name,
        "prior": s.prior,
        "tracker": s.kind,
        "config": config_to_dict(s.cfg),
    }


def _error(err: BaseException) -> tuple[str, tuple[int, str, dict[str, str]]]:
    if isinstance(err, ServiceError):
        return ("error", (err.status, err.message, err.headers))
    log.exception("fit worker %s: unexpected error", os.getpid())
    return ("error", (500, f"internal error in the fit worker: {type(err).__name__}: {err}", {}))


def lower_priority(nice: int, idle: bool) -> None:
    """Lower this process's CPU priority: ``os.nice(nice)``, then, with ``idle`` where the
    platform has it (Linux), the idle scheduling class ``SCHED_IDLE``."""
    if nice:
        os.nice(nice)
    if idle and hasattr(os, "SCHED_IDLE"):
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))


def _worker_main(conn: Any, setup: bytes, threads: int, nice: int, idle: bool) -> None:
    """A worker process: build sessions, fit their frames, drop them, until ``stop`` or EOF."""
    lower_priority(nice, idle)
    from armtrack.threads import set_threads
    from armtrack.tracker.service.schemas import SessionCreate
    from armtrack.tracker.service.upper_sessions import build_any_session

    set_threads(threads, opencv=True)
    models, base_cfg = pickle.loads(setup)
    sessions: dict[str, Any] = {}
    conn.send(("ready", os.getpid()))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return  # the server is gone
        op = msg[0]
        try:
            if op == "stop":
                conn.send(("ok", None))
                return
            if op == "create":
                _, body, fields_set = msg
                req = SessionCreate.model_validate(body)
                s = build_any_session(req, set(fields_set), models, base_cfg)
                sessions[s.id] = s
                reply: Any = ("ok", _meta(s))
            elif op == "fit":
                _, sid, frame, points, images, T, budgeted = msg
                s = sessions.get(sid)
                if s is None:
                    raise ServiceError(410, f"session {sid!r}: its state is gone from the worker")
                budget = _RemoteBudget(conn) if budgeted else None
                reply = ("ok", s.fit_frame(frame, points, images, T, budget))
            elif op == "drop":
                reply = ("ok", sessions.pop(msg[1], None) is not None)
            elif op == "sessions":
                reply = ("ok", sorted(sessions))
            else:
                raise ValueError(f"unknown worker request {op!r}")
        except Exception as err:  # every failure goes back to the server as an error reply
            reply = _error(err)
        conn.send(reply)


# ------------------------------------------------------------------------- the server's side
@dataclass(eq=False)
class _Job:
    msg: tuple[Any, ...]
    future: Future
    budget: Any = None
    generation: int | None = None  # a session's job: the worker generation holding its state


class _Worker:
    """One worker process and the thread that sends it its jobs, in order."""

    def __init__(self, pool: FitPool, index: int) -> None:
        self.pool, self.index = pool, index
        self.generation = 0
        self.jobs: queue.Queue[_Job] = queue.Queue()
        self.proc: Any = None
        self.conn: Any = None
        self.pid: int | None = None
        self.sessions: set[str] = set()
        self.ready = threading.Event()
        self.failed: str | None = None
        self.current: _Job | None = None  # the job last sent to the process
        self.thread = threading.Thread(
            target=self._run, name=f"armtrack-fit-worker-{index}", daemon=True
        )

    def _start(self) -> None:
        ctx = self.pool.context
        parent, child = ctx.Pipe()
        proc = ctx.Process(
            target=_worker_main,
            args=(child, self.pool.setup, self.pool.threads, self.pool.nice, self.pool.idle),
            name=f"armtrack-fit-{self.index}",
            daemon=True,
        )
        proc.start()
        child.close()
        if not parent.poll(_START_TIMEOUT_S):
            proc.kill()
            raise RuntimeError(f"fit worker {self.index} did not start in {_START_TIMEOUT_S:g} s")
        _, pid = parent.recv()
        self.proc, self.conn, self.pid = proc, parent, int(pid)
        self.generation += 1
        self.failed = None
        self.ready.set()
        log.info("fit worker %d started (pid %d)", self.index, self.pid)

    def _dead(self) -> bool:
        return self.failed is None and self.proc is not None and not self.proc.is_alive()

    def _run(self) -> None:
        try:
            self._start()
        except Exception as err:  # surfaces as 503 for the jobs sent here
            self.failed = f"{type(err).__name__}: {err}"
            log.exception("fit worker %d could not start", self.index)
            self.ready.set()
        while True:
            try:
                job = self.jobs.get(timeout=_WATCH_S)
            except queue.Empty:
                if self._dead():  # died while idle: restart it now, not at the next request
                    self._lost(None)
                continue
            if job.msg is _STOP:
                self._stop(job)
                return
            if self._dead():
                self._lost(None)
            if job.generation is not None and job.generation != self.generation:
                if job.msg[0] == "drop":  # its state died with the old process
                    job.future.set_result(False)
                else:
                    job.future.set_exception(self._lost_error())
                continue
            if self.failed is not None or self.conn is None:
                job.future.set_exception(self._lost_error())
                continue
            try:
                job.future.set_result(self._exchange(job))
            except (EOFError, OSError):
                self._lost(job)

    def _exchange(self, job: _Job) -> Any:
        self.current = job
        self.conn.send(job.msg)
        reply = self.conn.recv()
        if reply[0] == "ready":  # the fit is done: commit only if its budget still allows
            self.conn.send(job.budget.commit())
            reply = self.conn.recv()
        if reply[0] == "error":
            status, message, headers = reply[1]
            return ServiceError(status, message, headers)
        if job.msg[0] == "create":  # the session lives in this generation of the worker
            with self.pool._mutex:
                self.sessions.add(reply[1]["id"])
            return self.generation, reply[1]
        return reply[1]

    def _lost_error(self) -> WorkerLost:
        why = self.failed or "it stopped"
        return WorkerLost(
            503,
            f"the fit worker process of this session stopped ({why}); the session's state is "
            "lost: create a new session with POST /v1/sessions",
        )

    def _lost(self, job: _Job | None) -> None:
        self.proc.join(5)
        code = self.proc.exitcode
        self.failed = f"exit code {code}"
        log.error("fit worker %d (pid %s) stopped: exit code %s", self.index, self.pid, code)
        if job is not None:
            job.future.set_exception(self._lost_error())
        with self.pool._mutex:
            lost, self.sessions = set(self.sessions), set()
        self.pool.on_lost(lost, f"its fit worker process stopped (exit code {code})")
        self.ready.clear()
        try:
            self._start()
        except Exception as err:
            self.failed = f"{type(err).__name__}: {err}"
            log.exception("fit worker %d could not be restarted", self.index)
            self.ready.set()

    def _stop(self, job: _Job) -> None:
        if self.conn is not None and self.failed is None:
            try:
                self.conn.send(_STOP)
                self.conn.recv()
            except (EOFError, OSError):
                pass
        if self.proc is not None:
            self.proc.join(10)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join(5)
        job.future.set_result(None)

    def submit(
        self, msg: tuple[Any, ...], budget: Any = None, generation: int | None = None
    ) -> Future:
        f: Future = Future()
        self.jobs.put(_Job(msg, f, budget, generation))
        return f


def _result(future: Future) -> Any:
    out = future.result()
    if isinstance(out, ServiceError):
        raise out
    return out


class FitPool:
    """``n`` worker processes fitting the service's sessions (see the module docstring).

    Args:
        n: worker processes.
        models: the loaded joint-limit models by name (sent to every worker once).
        base_cfg: the server's base TrackConfig.
        threads: torch / OpenCV threads per worker.
        nice: CPU priority decrement of the workers (``os.nice``; 0: the server's).
        idle: also put the workers in the idle scheduling class where there is one (Linux
            ``SCHED_IDLE``): they then take only the CPU time that the server and other normal
            processes leave, a stronger yield than any niceness.
        on_lost: called with the ids of a dead worker's sessions and the reason (from a
            server thread), so the store can answer 410 for them.
    """

    def __init__(
        self,
        n: int,
        models: Mapping[str, Any],
        base_cfg: Any,
        *,
        threads: int = 1,
        nice: int = 10,
        idle: bool = True,
        on_lost: Callable[[set[str], str], None] | None = None,
    ) -> None:
        if n < 1:
            raise ValueError(f"fit processes: expected at least 1, got {n}")
        self.setup = pickle.dumps((dict(models), base_cfg))
        self.threads, self.nice, self.idle = int(threads), int(nice), bool(idle)
        self.on_lost_cb = on_lost
        # each worker forks from a process that imported these once (where the platform allows)
        self.context, _ = preloaded_context(
            self.threads, ["torch", "armtrack.tracker.service.upper_sessions"]
        )
        self.workers = [_Worker(self, i) for i in range(int(n))]
        self._mutex = threading.Lock()
        self._started = False
        self._closed = False

    def start(self) -> None:
        """Start the workers (idempotent); returns once they are ready."""
        with self._mutex:
            if self._closed:
                raise ServiceError(503, "the server is shutting down; no new sessions")
            if not self._started:
                self._started = True
                for w in self.workers:
                    w.thread.start()
        for w in self.workers:
            w.ready.wait(_START_TIMEOUT_S)

    def on_lost(self, session_ids: set[str], why: str) -> None:
        if self.on_lost_cb is not None and session_ids:
            self.on_lost_cb(session_ids, why)

    def pids(self) -> list[int | None]:
        """The workers' process ids (``None`` for one not started)."""
        return [w.pid for w in self.workers]

    def create(self, body: dict[str, Any], fields_set: set[str]) -> RemoteSession:
        """Build a session in the worker with the fewest sessions (blocking).

        Raises:
            ServiceError: the session builder's 404/422, 503 when no worker is running.
        """
        self.start()
        with self._mutex:
            live = [w for w in self.workers if w.ready.is_set() and w.failed is None]
            if not live:
                raise ServiceError(503, "no fit worker process is running; retry in a few seconds")
            w = min(live, key=lambda x: (len(x.sessions), x.index))
        gen, meta = _result(w.submit(("create", body, sorted(fields_set))))
        return RemoteSession(meta=meta, pool=self, worker=w, generation=gen)

    def worker_sessions(self, index: int) -> list[str]:
        """The ids of the sessions whose state worker ``index`` holds (asked of the worker)."""
        return list(_result(self.workers[index].submit(("sessions",))))

    def close(self) -> None:
        """Stop the workers after the jobs already queued (running fits finish first)."""
        with self._mutex:
            self._closed = True
            started = self._started
        if not started:
            return
        done = [w.submit(_STOP) for w in self.workers]
        for f in done:
            f.result()


@dataclass(eq=False)
class RemoteSession:
    """The server's side of a session fitted in a worker process: what the routes read (frame
    numbers, last pose, cameras) and :meth:`fit_frame`, which sends the frame to the worker.
    Same interface as :class:`armtrack.tracker.service.sessions.Session` for the routes."""

    meta: dict[str, Any]
    pool: FitPool
    worker: _Worker
    generation: int
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    frames: int = 0
    last_frame: int | None = None
    last_pose: dict[str, Any] | None = None
    busy: bool = False

    @property
    def id(self) -> str:
        return str(self.meta["id"])

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.meta["cameras"])

    @property
    def rig_cameras(self) -> int:
        return int(self.meta["rig_cameras"])

    @property
    def limits_name(self) -> str | None:
        return self.meta["limits"]

    @property
    def prior(self) -> str:
        return str(self.meta["prior"])

    @property
    def kind(self) -> str:
        return str(self.meta["tracker"])

    @property
    def config(self) -> dict[str, Any]:
        return self.meta["config"]

    def next_frame(self, frame: int | None) -> int:
        """As :meth:`armtrack.tracker.service.sessions.Session.next_frame`."""
        from armtrack.tracker.service.sessions import check_next_frame

        return check_next_frame(self.last_frame, frame)

    def _alive(self) -> None:
        if self.worker.generation != self.generation or self.worker.failed is not None:
            raise self.worker._lost_error()

    def fit_frame(
        self,
        frame: int,
        points_mm: Any,
        images: Mapping[str, bytes] | None,
        T_world_thorax: Any,
        budget: Any = None,
    ) -> dict[str, Any] | None:
        """Fit one frame in the session's worker (blocking); as ``Session.fit_frame``.

        Raises:
            ServiceError: the fit's 422/500, 503 (:class:`WorkerLost`) when the worker died.
        """
        self._alive()
        msg = ("fit", self.id, frame, points_mm, images, T_world_thorax, budget is not None)
        out = _result(self.worker.submit(msg, budget, self.generation))
        if out is not None:
            self.frames += 1
            self.last_frame = frame
            self.last_pose = out["pose"]
        return out

    def busy_sent(self) -> bool:
        """Whether a fit of this session has been sent to its worker and not answered yet."""
        job = self.worker.current
        return job is not None and job.msg[1:2] == (self.id,) and not job.future.done()

    def close(self) -> None:
        """Drop the session's state in its worker (queued after its running fit; no wait)."""
        with self.pool._mutex:
            self.worker.sessions.discard(self.id)
        self.worker.submit(("drop", self.id), generation=self.generation)

    def info(self) -> dict[str, Any]:
        """``GET /v1/sessions/{id}``: as ``Session.info``."""
        from armtrack.tracker.service.sessions import session_info

        return session_info(self)
