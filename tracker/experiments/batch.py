# size: the scheduler and its fault handling (records, dead workers, full disks) are one protocol.
"""Batch runs: every task of an experiment plan, on a local process pool or a Ray cluster.

:func:`run_batch` takes a :class:`armtrack.tracker.experiments.experiment.Plan` and a RUNS folder, runs every task
that is not done yet in dependency order — limits and renders first, then stereo clouds, then the
tracking runs — and then writes the summary (:func:`write_summary`). A task is done when its
folder holds ``result.json`` with status ``done`` *and* its checksums still hold (below).
Layout of the RUNS folder::

    RUNS/experiment.yaml        the experiment file as given
    RUNS/plan.json              every task: kind, id, folder, inputs, summary labels
    RUNS/batch.log              what each invocation did (appended)
    RUNS/limits/<id>/           model.json, limits_config.yaml, subject/
    RUNS/scenes/<id>/           a rendered scene folder (tracker.scene_dir)
    RUNS/clouds/<id>/           <frame:06d>.ply per frame
    RUNS/runs/<id>/             poses.json, metrics.json, track_config.yaml
    RUNS/<kind>/<id>/result.json  status (done | failed), error, traceback, attempts, seconds,
                                the resolved inputs (spec), the ids of the tasks it used, and
                                checksums: SHA-256 of its inputs and of each output file
    RUNS/<kind>/<id>/run.log    the task's log
    RUNS/summary.csv            one row per run: labels, status, metrics (deterministic)
    RUNS/timings.csv            seconds per stage of each run (render, stereo, fit)

**Atomic tasks.** A task writes into a hidden folder ``.<id>.partial-*`` beside its final one
and renames it into place when it has finished (done *or* failed), so a task interrupted at any
moment — Ctrl-C, a killed worker, a killed batch — leaves no folder that looks complete; the
batch removes the partial folders when all its tasks have ended (else the next run does) and does
the task again. A failed task's folder keeps only ``result.json`` and ``run.log``.

**Backends** (:mod:`armtrack.tracker.experiments.backends`): ``local`` runs tasks in a pool of
``workers`` spawned processes; ``ray`` submits the same function as Ray tasks. Every task caps
torch, OpenCV and OpenMP to ``threads_per_task`` threads (default 1), so results do not depend on
the backend or the number of workers.

**Stopping.** Ctrl-C or SIGTERM stops the batch: tasks not started are dropped, the workers are
terminated, and the next run resumes. Local workers also die with the batch process when it is
killed outright (``kill -9``).

**Checksums and reuse.** Each ``result.json`` records ``checksums``: the SHA-256 of every file the
task read (:func:`armtrack.tracker.experiments.runners.input_checksums`: its config, the scene's
``scene.yaml``, ``calibration.yaml``, ``truth.json``, one manifest digest of its images, its
clouds, the limits model) and of every file it wrote. A later invocation reuses a done task only
if both still match today's files; otherwise it runs it again and ``batch.log`` says why
(``rerun: <id>: scene.yaml changed since the run``, ``... does not match its checksum``), and so
are the tasks that depend on a task run again. A worker refuses to read a cached file of another
task that no longer matches that task's record (an :class:`armtrack.errors.InputError` naming
it), so a corrupt cloud or image is rebuilt, never read.

**Failures.** An exception in a task is recorded in its ``result.json`` (``"Type: message"`` and
the traceback) and the other tasks go on; a task is retried up to ``retry`` times within one
invocation. A later invocation runs a failed task again when the failure was the environment's
(``transient``: its worker died, the disk was full or failed, memory ran out), when its inputs
changed since, or with ``only_failed`` (which runs just the failed ones); other failures are left
alone. Tasks whose dependency failed are recorded as failed too (``DependencyFailed``). A task
that cannot even record its failure (a full disk) leaves no folder at all: the next invocation
runs it.

**Dead workers.** A local worker that dies (killed, out of memory, ``os._exit``) breaks the whole
pool: the task it ran is recorded as failed (``WorkerDied`` with the exit code or signal, found
from the pid in its partial folder's name), the tasks of the other workers are run again without
counting the attempt.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import logging
import os
import shutil
import signal
import socket
import threading
import time
import traceback
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, wait
from pathlib import Path
from typing import Any

from armtrack.fileio import atomic_write
from armtrack.threads import available_cpus, set_threads
from armtrack.tracker.experiments.backends import BACKENDS, BatchError, LocalBackend, RayBackend
from armtrack.tracker.experiments.experiment import Plan, Task
from armtrack.tracker.experiments.runners import RUNNERS as _RUNNERS
from armtrack.tracker.experiments.runners import (
    DigestCache,
    check_cached_inputs,
    input_checksums,
    output_checksums,
    reuse_problem,
    tasks_to_run,
)
from armtrack.tracker.experiments.summary import (
    METRIC_COLUMNS,
    RESULT_FILE,
    read_plan,
    read_result,
    summary_rows,
    write_summary,
)

__all__ = [
    "BACKENDS",
    "METRIC_COLUMNS",
    "RESULT_FILE",
    "BatchError",
    "BatchInterrupted",
    "BatchResult",
    "clean_partials",
    "execute_task",
    "read_plan",
    "read_result",
    "reuse_problem",
    "run_batch",
    "summary_rows",
    "task_state",
    "write_summary",
]

log = logging.getLogger(__name__)

#: ``errno`` values of an ``OSError`` that is the machine's fault, not the task's: a full disk
#: or quota, an I/O error, no memory or file handles left. Such a failure is ``transient``.
TRANSIENT_ERRNOS = frozenset(
    {errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.ENOMEM, errno.EMFILE, errno.ENFILE}
)


class BatchInterrupted(KeyboardInterrupt):
    """The batch was stopped by SIGTERM (SIGINT gives a plain ``KeyboardInterrupt``)."""


# ----------------------------------------------------------------------------- one task


def _partial_dir(final: Path) -> Path:
    return final.parent / f".{final.name}.partial-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def _publish(partial: Path, final: Path, result: Mapping[str, Any]) -> None:
    """Write ``result.json`` into ``partial`` and rename the folder into place (replacing an
    earlier failed attempt)."""
    with atomic_write(partial / RESULT_FILE) as f:
        json.dump(result, f, indent=1, default=str)
        f.write("\n")
    if final.exists():
        shutil.rmtree(final)
    os.replace(partial, final)


def execute_task(
    task: Mapping[str, Any], runs_dir: str, threads: int = 1, attempt: int = 1
) -> dict[str, Any]:
    """Run one task (a :meth:`armtrack.tracker.experiments.experiment.Task.to_dict`) into its folder; never raises.

    The same function runs in a local worker process and as a Ray task. The task's input
    checksums are taken before it runs, its output checksums after; when its folder cannot be
    written at all (a full disk), the partial folder is removed and nothing is left on disk.

    Returns:
        The task's ``result.json`` content (``status`` done or failed).
    """
    t_start = time.perf_counter()
    runs = Path(runs_dir)
    final = runs / task["out"]
    partial = _partial_dir(final)
    try:
        set_threads(threads, opencv=True)
        final.parent.mkdir(parents=True, exist_ok=True)
        partial.mkdir()
        handler = logging.FileHandler(partial / "run.log", encoding="utf-8")
    except Exception as err:  # nothing could be written: report it, leave nothing behind
        shutil.rmtree(partial, ignore_errors=True)
        return _unrecorded(task, err, attempt, time.perf_counter() - t_start)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    old_level = root.level
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    logging.captureWarnings(True)
    status, error, tb, info, transient = "done", None, None, {}, False
    sums: dict[str, Any] = {"algorithm": "sha256", "inputs": None, "outputs": None}
    cache: DigestCache = {}
    try:
        logging.getLogger("armtrack.tracker.experiments.batch").info(
            "task %s (%s), attempt %d, %d thread(s)", task["id"], task["kind"], attempt, threads
        )
        sums["inputs"] = input_checksums(task, runs, cache)
        check_cached_inputs(task, runs, cache)
        info = _RUNNERS[task["kind"]](task["spec"], partial, runs)
        sums["outputs"] = output_checksums(partial)
    except Exception as err:
        status, error, tb = "failed", _one_line(err), traceback.format_exc()
        transient = _is_transient(err)
        logging.getLogger("armtrack.tracker.experiments.batch").error(
            "task %s failed:\n%s", task["id"], tb
        )
        for p in partial.iterdir():  # a failed task keeps only its log and result
            if p.name != "run.log":
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
        handler.close()
    seconds = time.perf_counter() - t_start
    result = _result_doc(task, status, error, tb, attempt, seconds, info, sums, transient)
    try:
        _publish(partial, final, result)
    except Exception as err:  # the disk filled up at the end: better nothing than half a record
        shutil.rmtree(partial, ignore_errors=True)
        return _unrecorded(task, err, attempt, seconds)
    return result


def _is_transient(err: BaseException) -> bool:
    """Whether a task's exception (or one it was raised from) is the machine's fault."""
    seen: set[int] = set()
    e: BaseException | None = err
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, MemoryError) or (isinstance(e, OSError) and e.errno in TRANSIENT_ERRNOS):
            return True
        e = e.__cause__ or e.__context__
    return False


def _unrecorded(
    task: Mapping[str, Any], err: BaseException, attempt: int, seconds: float
) -> dict[str, Any]:
    """The result of a task whose folder could not be written: failed, ``recorded`` false."""
    logging.getLogger("armtrack.tracker.experiments.batch").error(
        "task %s: could not write its folder: %s", task["id"], err
    )
    doc = _result_doc(
        task,
        "failed",
        _one_line(err),
        traceback.format_exc(),
        attempt,
        seconds,
        {},
        None,
        _is_transient(err),
    )
    doc["recorded"] = False
    return doc


def _one_line(err: BaseException) -> str:
    msg = " ".join(str(err).split())
    return f"{type(err).__name__}: {msg}" if msg else type(err).__name__


def _result_doc(
    task: Mapping[str, Any],
    status: str,
    error: str | None,
    tb: str | None,
    attempt: int,
    seconds: float,
    info: Mapping[str, Any],
    checksums: Mapping[str, Any] | None = None,
    transient: bool = False,
) -> dict[str, Any]:
    from armtrack.tracker.experiments.experiment import code_version

    return {
        "format": "armtrack-batch-task",
        "version": 1,
        "id": task["id"],
        "kind": task["kind"],
        "status": status,
        "error": error,
        "traceback": tb,
        "attempts": attempt,
        "seconds": seconds,
        "info": dict(info),
        "label": dict(task["label"]),
        "deps": list(task["deps"]),
        "spec": task["spec"],
        "code_version": code_version(),
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "transient": transient,
        "checksums": None if checksums is None else dict(checksums),
    }


def _record_failure(
    runs: Path, task: Task, error: str, attempt: int, transient: bool = False
) -> dict[str, Any]:
    """The driver's record of a task that could not run (dependency failed, worker died); when
    even that cannot be written (a full disk), the record stays in memory only."""
    final = runs / task.out
    partial = _partial_dir(final)
    result = _result_doc(task.to_dict(), "failed", error, None, attempt, 0.0, {}, None, transient)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        partial.mkdir()
        (partial / "run.log").write_text(error + "\n", encoding="utf-8")
        _publish(partial, final, result)
    except OSError as err:
        shutil.rmtree(partial, ignore_errors=True)
        log.error("%s: could not record its failure (%s): the next run does it again", task.id, err)
        result["recorded"] = False
    return result


# ----------------------------------------------------------------------------- the batch


@dataclasses.dataclass
class BatchResult:
    """What one invocation did: counts per outcome, the summary path, the seconds it took, and
    the finished tasks run again (``rerun``: id and reason, as in ``batch.log``)."""

    executed: int
    done: int
    failed: int
    skipped: int
    runs: int
    runs_done: int
    runs_failed: int
    summary_csv: Path
    seconds: float
    failures: list[tuple[str, str]]
    rerun: list[tuple[str, str]] = dataclasses.field(default_factory=list)


def task_state(runs_dir: str | Path, task: Task) -> str:
    """``done``, ``failed`` or ``pending`` from the task folder's ``result.json``."""
    r = read_result(Path(runs_dir) / task.out)
    return "pending" if r is None else str(r["status"])


def clean_partials(runs_dir: str | Path) -> int:
    """Remove the ``.<id>.partial-*`` folders left by interrupted tasks; returns how many."""
    n = 0
    for kind in ("limits", "scenes", "clouds", "runs"):
        d = Path(runs_dir) / kind
        if d.is_dir():
            for p in d.glob(".*.partial-*"):
                shutil.rmtree(p, ignore_errors=True)
                n += 1
    return n


@contextlib.contextmanager
def _locked(runs: Path) -> Iterator[None]:
    import fcntl

    runs.mkdir(parents=True, exist_ok=True)
    with open(runs / ".batch.lock", "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise BatchError(
                f"{runs}: another armtrack batch is running on this folder; wait for it to finish "
                "or use another -o"
            ) from None
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


@contextlib.contextmanager
def _sigterm_stops() -> Iterator[None]:
    """While inside, SIGTERM raises :class:`BatchInterrupted` (in the main thread only), so a
    terminated batch stops its workers and leaves its RUNS folder resumable, as Ctrl-C does."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum: int, frame: Any) -> None:
        raise BatchInterrupted(f"stopped by signal {signal.Signals(signum).name}")

    old = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def run_batch(
    plan: Plan,
    runs_dir: str | Path,
    *,
    backend: str = "local",
    address: str | None = None,
    workers: int | None = None,
    threads_per_task: int = 1,
    retry: int = 0,
    only_failed: bool = False,
    experiment_text: str | None = None,
    on_event: Callable[[str, Task, dict[str, Any] | None], None] | None = None,
) -> BatchResult:
    """Run every task of ``plan`` that is not done yet, then write the summary.

    Args:
        plan: the experiment's tasks (:func:`armtrack.tracker.experiments.experiment.plan_experiment`).
        runs_dir: the RUNS folder (created; see the module docstring).
        backend: ``local`` (process pool) or ``ray``.
        address: the Ray cluster (``ray``), e.g. ``"auto"`` or ``"ray://host:10001"``; default a
            local cluster.
        workers: tasks at once (default: the CPUs this process may use).
        threads_per_task: threads of torch / OpenCV / OpenMP in each task.
        retry: how many times a failed task is tried again in this invocation.
        only_failed: run only the tasks that failed before (and nothing pending).
        experiment_text: the experiment file's text, saved as ``RUNS/experiment.yaml``.
        on_event: ``on_event(event, task, result)`` with event ``start`` (once per task to run,
            before anything runs, result ``None``), ``done``, ``failed`` or ``retry``.

    Raises:
        BatchError: the folder is used by another batch, an unknown backend, Ray unavailable.
        KeyboardInterrupt: Ctrl-C, or :class:`BatchInterrupted` on SIGTERM: passed on after
            terminating the workers (the next run removes their partial folders and resumes).
    """
    if backend not in BACKENDS:
        raise BatchError(f"unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    if retry < 0 or threads_per_task < 1 or (workers is not None and workers < 1):
        raise BatchError("retry must be ≥ 0, threads_per_task and workers ≥ 1")
    runs = Path(runs_dir).resolve()
    t0 = time.perf_counter()
    with _sigterm_stops(), _locked(runs):
        removed = clean_partials(runs)
        if experiment_text is not None:
            with atomic_write(runs / "experiment.yaml") as f:
                f.write(experiment_text)
        with atomic_write(runs / "plan.json") as f:
            json.dump(plan.to_dict(), f, indent=1, default=str)
            f.write("\n")
        by_id = {t.id: t for t in plan.tasks}
        found = {t.id: read_result(runs / t.out) for t in plan.tasks}
        state = {i: "pending" if r is None else str(r["status"]) for i, r in found.items()}
        todo, rerun = tasks_to_run(runs, plan.tasks, found, only_failed)
        skipped = len(plan.tasks) - len(todo)
        prior_attempts = {t.id: int((found[t.id] or {}).get("attempts", 0)) for t in todo}
        for t in todo:
            state[t.id] = "pending"
        for task_id, why in rerun:
            _log_line(runs, f"rerun: {task_id}: {why}")
        _log_line(
            runs,
            f"start: {len(todo)} task(s) to run ({len(rerun)} again), {skipped} skipped, "
            f"backend {backend}, {removed} partial folder(s) removed",
        )
        for t in todo:
            if on_event is not None:
                on_event("start", t, None)
        executed, failures = 0, []
        if todo:
            n_workers = workers or available_cpus()
            be: Any = (
                LocalBackend(n_workers, threads_per_task, execute_task)
                if backend == "local"
                else RayBackend(n_workers, threads_per_task, address, execute_task)
            )
            interrupted = True
            try:
                executed, failures = _schedule(
                    be, runs, todo, by_id, state, prior_attempts, retry, on_event
                )
                interrupted = False
                clean_partials(runs)  # every task has ended: left only by workers that died
            finally:
                be.close(cancel=interrupted)
                if interrupted:
                    _log_line(runs, "interrupted: run the same command again to resume")
        summary = write_summary(plan, runs)
        counts = {s: 0 for s in ("done", "failed", "pending")}
        for t in plan.runs:  # every task run here has ended, so `state` is what is on disk
            counts[state[t.id]] += 1
        result = BatchResult(
            executed=executed,
            done=sum(1 for t in todo if state[t.id] == "done"),
            failed=sum(1 for t in todo if state[t.id] == "failed"),
            skipped=skipped,
            runs=len(plan.runs),
            runs_done=counts["done"],
            runs_failed=counts["failed"],
            summary_csv=summary,
            seconds=time.perf_counter() - t0,
            failures=failures,
            rerun=rerun,
        )
        _log_line(
            runs,
            f"end: {result.executed} executed, {result.done} done, {result.failed} failed in "
            f"{result.seconds:.1f} s; runs {result.runs_done}/{result.runs} done",
        )
        return result


def _schedule(
    be: Any,
    runs: Path,
    todo: Sequence[Task],
    by_id: Mapping[str, Task],
    state: dict[str, str],
    prior_attempts: Mapping[str, int],
    retry: int,
    on_event: Callable[[str, Task, dict[str, Any] | None], None] | None,
) -> tuple[int, list[tuple[str, str]]]:
    """Submit tasks as their dependencies finish; returns (tasks executed, failures)."""
    waiting = list(todo)
    attempts = {t.id: 0 for t in todo}
    running: dict[Future, Task] = {}
    executed = 0
    failures: list[tuple[str, str]] = []
    errors: dict[str, str | None] = {}

    def finish(task: Task, result: dict[str, Any]) -> None:
        state[task.id] = result["status"]
        if result["status"] == "failed":
            errors[task.id] = result.get("error")
            failures.append((task.id, str(result.get("error"))))
            unrecorded = " (not recorded: the next run does it again)" * (
                result.get("recorded") is False
            )
            _log_line(runs, f"failed: {task.id}: {result.get('error')}{unrecorded}")
        if on_event is not None:
            on_event(result["status"], task, result)

    def ended(task: Task, result: dict[str, Any]) -> None:
        if result["status"] == "failed" and attempts[task.id] <= retry:
            if on_event is not None:
                on_event("retry", task, result)
            waiting.append(task)
            return
        finish(task, result)

    while waiting or running:
        still = []
        for t in waiting:
            dep_states = [state.get(d, "done") for d in t.deps if d in by_id]
            if any(s == "failed" for s in dep_states):
                bad = next(d for d in t.deps if state.get(d) == "failed")
                why = errors.get(bad) or (read_result(runs / by_id[bad].out) or {}).get("error")
                msg = f"DependencyFailed: {bad} failed ({why})"
                finish(t, _record_failure(runs, t, msg, prior_attempts[t.id] + 1))
            elif all(s == "done" for s in dep_states):
                attempts[t.id] += 1
                running[be.submit(t, runs, prior_attempts[t.id] + attempts[t.id])] = t
            else:
                still.append(t)
        waiting = still
        if not running:
            if waiting:  # cannot happen with a well-formed plan: report instead of spinning
                for t in waiting:
                    finish(t, _record_failure(runs, t, "DependencyMissing", 1))
                waiting = []
            break
        done, _ = wait(list(running), return_when=FIRST_COMPLETED)
        for fut in done:
            t = running.pop(fut, None)
            if t is None:  # a task of a broken pool, already queued again
                continue
            try:
                result = fut.result()
            except Exception as err:
                if not be.is_crash(err):
                    raise
                # the other tasks of a local pool died with it: find the one whose worker died
                victims = [t, *running.values()] if be.crash_kills_all else [t]
                if be.crash_kills_all:
                    running.clear()
                for v, res in _crash_results(be, runs, victims, err, prior_attempts, attempts):
                    if res is None:  # not its fault: run again, that attempt does not count
                        attempts[v.id] -= 1
                        waiting.append(v)
                    else:
                        executed += 1
                        ended(v, res)
                continue
            executed += 1
            ended(t, result)
    return executed, failures


def _crash_results(
    be: Any,
    runs: Path,
    victims: Sequence[Task],
    err: BaseException,
    prior_attempts: Mapping[str, int],
    attempts: Mapping[str, int],
) -> list[tuple[Task, dict[str, Any] | None]]:
    """After a worker died: a ``WorkerDied`` record for the task(s) whose worker died, ``None``
    for those that only went down with the pool.

    A task's worker is known from its partial folder ``.<id>.partial-<pid>-*``; the backend names
    the pids that died on their own (``dead_workers``: pid → exit code). When no running task can
    be matched (the worker died before it made its folder), the first one is blamed.
    """
    dead: Mapping[int, int] = getattr(be, "dead_workers", dict)()
    blamed: dict[str, tuple[int, int] | None] = {}
    for v in victims:
        final = runs / v.out
        for p in final.parent.glob(f".{final.name}.partial-*"):
            pid = p.name.rsplit(".partial-", 1)[1].split("-", 1)[0]
            if pid.isdigit() and int(pid) in dead:
                blamed[v.id] = (int(pid), dead[int(pid)])
                shutil.rmtree(p, ignore_errors=True)  # its worker is gone: nothing will finish it
    if not blamed:
        blamed[victims[0].id] = None
    out: list[tuple[Task, dict[str, Any] | None]] = []
    for v in victims:
        if v.id not in blamed:
            out.append((v, None))
            continue
        who = blamed[v.id]
        how = "" if who is None else f" (pid {who[0]}, {_exit_words(who[1])})"
        msg = (
            f"WorkerDied: the worker process running this task ended abruptly{how}: killed, out "
            f"of memory, or it called os._exit ({_one_line(err)})"
        )
        attempt = prior_attempts[v.id] + attempts[v.id]
        out.append((v, _record_failure(runs, v, msg, attempt, transient=True)))
    return out


def _exit_words(code: int) -> str:
    """``killed by SIGKILL`` or ``exit code 3`` from a process's exit code."""
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def _log_line(runs: Path, message: str) -> None:
    """Append a stamped line to ``RUNS/batch.log`` (a full disk only costs the line)."""
    stamp = time.strftime("%Y-%m-%dT%H:%M:%S")
    try:
        with open(runs / "batch.log", "a", encoding="utf-8") as f:
            f.write(f"{stamp} {message}\n")
    except OSError as err:
        log.error("%s/batch.log: could not write %r (%s)", runs, message, err)
