"""Batch runs: every task of an experiment plan, on a local process pool or a Ray cluster.

:func:`run_batch` takes a :class:`armtrack.tracker.experiments.experiment.Plan` and a RUNS folder, runs every task
that is not done yet (a task is done when its folder holds ``result.json`` with status ``done``)
in dependency order — limits and renders first, then stereo clouds, then the tracking runs — and
then writes the summary (:func:`write_summary`). Layout of the RUNS folder::

    RUNS/experiment.yaml        the experiment file as given
    RUNS/plan.json              every task: kind, id, folder, inputs, summary labels
    RUNS/batch.log              what each invocation did (appended)
    RUNS/limits/<id>/           model.json, limits_config.yaml, subject/
    RUNS/scenes/<id>/           a rendered scene folder (tracker.scene_dir)
    RUNS/clouds/<id>/           <frame:06d>.ply per frame
    RUNS/runs/<id>/             poses.json, metrics.json, track_config.yaml
    RUNS/<kind>/<id>/result.json  status (done | failed), error, traceback, attempts, seconds,
                                the resolved inputs (spec) and the ids of the tasks it used
    RUNS/<kind>/<id>/run.log    the task's log
    RUNS/summary.csv            one row per run: labels, status, metrics (deterministic)
    RUNS/timings.csv            seconds per stage of each run (render, stereo, fit)

**Atomic tasks.** A task writes into a hidden folder ``.<id>.partial-*`` beside its final one
and renames it into place when it has finished (done *or* failed), so a task interrupted at any
moment — Ctrl-C, a killed worker, a killed batch — leaves no folder that looks complete; the
next run removes the partial folders and does the task again. A failed task's folder keeps only
``result.json`` and ``run.log``.

**Backends.** ``local`` runs tasks in a pool of ``workers`` processes (spawned, not forked);
``ray`` submits the same function as Ray tasks (``ray.init(address)``; a local cluster sized to
``workers`` when no address is given). Every task caps torch, OpenCV and OpenMP to
``threads_per_task`` threads (default 1), so results do not depend on the backend or the number
of workers, and ``workers`` tasks keep as many cores busy without oversubscribing them.

**Failures.** An exception in a task is recorded in its ``result.json`` (``"Type: message"`` and
the traceback) and the other tasks go on; a task is retried up to ``retry`` times within one
invocation; later invocations leave failed tasks alone unless ``only_failed`` (which re-runs just
those). Tasks whose dependency failed are recorded as failed too (``DependencyFailed``).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import logging
import math
import os
import shutil
import socket
import time
import traceback
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, wait
from pathlib import Path
from typing import Any

from armtrack.tracker.experiments.experiment import Plan, Task
from armtrack.tracker.experiments.report_data import LEADING_COLUMNS, METRIC_COLUMNS
from armtrack.tracker.experiments.report_data import TIMING_COLUMNS as _TIMING_VALUE_COLUMNS

from armtrack.fileio import atomic_write

__all__ = [
    "BACKENDS",
    "METRIC_COLUMNS",
    "RESULT_FILE",
    "BatchError",
    "BatchResult",
    "clean_partials",
    "execute_task",
    "read_plan",
    "read_result",
    "run_batch",
    "summary_rows",
    "task_state",
    "write_summary",
]

log = logging.getLogger(__name__)

RESULT_FILE = "result.json"
BACKENDS = ("local", "ray")

#: Label columns of ``summary.csv`` after ``run_id``; the metric columns (``METRIC_COLUMNS``,
#: copied from each run's ``metrics.json``) come after ``status``: the contract that
#: :mod:`armtrack.tracker.experiments.report_data` reads.
LABEL_COLUMNS = LEADING_COLUMNS[1:]
#: Columns of ``timings.csv``.
TIMING_COLUMNS = ("run_id", "scene", "setting", *_TIMING_VALUE_COLUMNS)

#: Environment variables that cap the threads of OpenMP / BLAS libraries in a worker.
THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")


class BatchError(RuntimeError):
    """A batch that cannot start (RUNS folder locked or unusable, Ray missing or unreachable)."""


# ----------------------------------------------------------------------------- one task


def _cap_threads(n: int) -> None:
    for k in THREAD_ENV:
        os.environ[k] = str(n)
    import cv2
    import torch

    torch.set_num_threads(n)
    with contextlib.suppress(RuntimeError):  # already set once in this process
        torch.set_num_interop_threads(n)
    cv2.setNumThreads(n)


def _init_worker(threads: int) -> None:
    """Process-pool initializer: cap the threads before torch / OpenCV start their pools."""
    for k in THREAD_ENV:
        os.environ[k] = str(threads)


def _run_limits(spec: Mapping[str, Any], out: Path, runs: Path) -> dict[str, Any]:
    from armtrack.limits.cli import fit_files
    from armtrack.limits.model import LimitsConfig
    from armtrack.limits.synth import SubjectROM, write_synthetic_subject

    from armtrack.config import load_config, save_config

    rom = load_config(SubjectROM, spec["subject"])
    cfg = load_config(LimitsConfig, spec["config"])
    subject = write_synthetic_subject(
        out / "subject",
        rom,
        seed=int(spec["seed"]),
        n_frames=int(spec["n_frames"]),
        noise_mm=float(spec["noise_mm"]),
        n_uniform=1000,
        n_band=100,
        n_inverted=50,
        n_valid=100,
    )
    t0 = time.perf_counter()
    model = fit_files([subject / "trials.csv"], config=cfg)
    model.save(out / "model.json")
    save_config(cfg, out / "limits_config.yaml")
    return {"fit_s": time.perf_counter() - t0, "primitives": int(model.blobs.n_primitives)}


def _run_render(spec: Mapping[str, Any], out: Path, runs: Path) -> dict[str, Any]:
    from armtrack.tracker.synthetic.scene import render_scene, scene_from_mapping

    scene = scene_from_mapping(spec["scene"])
    t0 = time.perf_counter()
    result = render_scene(scene, out, spec["frames"], depth=bool(spec.get("depth", False)))
    return {"render_s": time.perf_counter() - t0, "render_frames": len(result.rendered)}


def _in_runs(path: str, runs: Path) -> Path:
    p = Path(path)
    return p if p.is_absolute() else runs / p


def _run_clouds(spec: Mapping[str, Any], out: Path, runs: Path) -> dict[str, Any]:
    from armtrack.tracker.sensing.pointcloud import write_scene_clouds
    from armtrack.tracker.sensing.stereo import StereoConfig

    from armtrack.config import load_config

    cfg = load_config(StereoConfig, spec["stereo"])
    return write_scene_clouds(_in_runs(spec["scene_dir"], runs), out, cfg, spec["frames"])


def _run_track(spec: Mapping[str, Any], out: Path, runs: Path) -> dict[str, Any]:
    from armtrack.tracker.fitting.sequence import TrackConfig, track_scene

    from armtrack.config import load_config

    cfg = load_config(TrackConfig, spec["track"])
    model = None
    model_path = spec.get("limits_model")
    if model_path is not None:
        from armtrack.limits.model import JointLimitModel

        model = JointLimitModel.load(_in_runs(model_path, runs), side="right")
    run = track_scene(
        _in_runs(spec["scene_dir"], runs),
        out,
        cfg,
        model,
        frames=spec["frames"],
        clouds_dir=_in_runs(spec["clouds_dir"], runs),
        limits_path=model_path,
    )
    fit_s = sum(p.fit_time_s for p in run.poses)
    return {"fit_s": fit_s, "fit_frames": len(run.poses), "has_truth": run.metrics is not None}


_RUNNERS: dict[str, Callable[[Mapping[str, Any], Path, Path], dict[str, Any]]] = {
    "limits": _run_limits,
    "render": _run_render,
    "clouds": _run_clouds,
    "track": _run_track,
}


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


def read_result(folder: str | Path) -> dict[str, Any] | None:
    """A task folder's ``result.json`` (``None`` when absent or unreadable: not done)."""
    try:
        data = json.loads((Path(folder) / RESULT_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("status") in ("done", "failed") else None


def execute_task(
    task: Mapping[str, Any], runs_dir: str, threads: int = 1, attempt: int = 1
) -> dict[str, Any]:
    """Run one task (a :meth:`armtrack.tracker.experiments.experiment.Task.to_dict`) into its folder; never raises.

    The same function runs in a local worker process and as a Ray task.

    Returns:
        The task's ``result.json`` content (``status`` done or failed).
    """
    t_start = time.perf_counter()
    _cap_threads(threads)
    runs = Path(runs_dir)
    final = runs / task["out"]
    final.parent.mkdir(parents=True, exist_ok=True)
    partial = _partial_dir(final)
    partial.mkdir()
    handler = logging.FileHandler(partial / "run.log", encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    old_level = root.level
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    logging.captureWarnings(True)
    status, error, tb, info = "done", None, None, {}
    try:
        logging.getLogger("armtrack.tracker.experiments.batch").info(
            "task %s (%s), attempt %d, %d thread(s)", task["id"], task["kind"], attempt, threads
        )
        info = _RUNNERS[task["kind"]](task["spec"], partial, runs)
    except Exception as err:
        status, error, tb = "failed", _one_line(err), traceback.format_exc()
        logging.getLogger("armtrack.tracker.experiments.batch").error(
            "task %s failed:\n%s", task["id"], tb
        )
        for p in partial.iterdir():  # a failed task keeps only its log and result
            if p.name != "run.log":
                shutil.rmtree(p) if p.is_dir() else p.unlink()
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
        handler.close()
    result = _result_doc(task, status, error, tb, attempt, time.perf_counter() - t_start, info)
    _publish(partial, final, result)
    return result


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
    }


def _record_failure(runs: Path, task: Task, error: str, attempt: int) -> dict[str, Any]:
    """The driver's record of a task that could not run (dependency failed, worker died)."""
    final = runs / task.out
    final.parent.mkdir(parents=True, exist_ok=True)
    partial = _partial_dir(final)
    partial.mkdir()
    (partial / "run.log").write_text(error + "\n", encoding="utf-8")
    result = _result_doc(task.to_dict(), "failed", error, None, attempt, 0.0, {})
    _publish(partial, final, result)
    return result


# ----------------------------------------------------------------------------- backends


class _LocalBackend:
    """A pool of spawned worker processes (``concurrent.futures``)."""

    name = "local"
    crash_kills_all = True  # a dead worker breaks the whole pool

    def __init__(self, workers: int, threads: int) -> None:
        self.workers, self.threads = workers, threads
        self._pool = self._new_pool()

    def _new_pool(self) -> Any:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        return ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(self.threads,),
        )

    def submit(self, task: Task, runs: Path, attempt: int) -> Future:
        return self._pool.submit(execute_task, task.to_dict(), str(runs), self.threads, attempt)

    def is_crash(self, err: BaseException) -> bool:
        from concurrent.futures.process import BrokenProcessPool

        if isinstance(err, BrokenProcessPool):
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new_pool()
            return True
        return False

    def close(self, cancel: bool = False) -> None:
        self._pool.shutdown(wait=not cancel, cancel_futures=cancel)


class _RayBackend:
    """Ray tasks (``num_cpus=1`` each) on a cluster, or on a local one started here."""

    name = "ray"
    crash_kills_all = False

    def __init__(self, workers: int, threads: int, address: str | None) -> None:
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
        self._remote = ray.remote(num_cpus=threads, max_retries=0)(execute_task)
        self.workers = max(1, int(ray.cluster_resources().get("CPU", workers)) // threads)

    def submit(self, task: Task, runs: Path, attempt: int) -> Future:
        ref = self._remote.remote(task.to_dict(), str(runs), self.threads, attempt)
        return ref.future()

    def is_crash(self, err: BaseException) -> bool:
        exc = self._ray.exceptions
        return isinstance(err, exc.WorkerCrashedError | exc.NodeDiedError | exc.RayTaskError)

    def close(self, cancel: bool = False) -> None:
        self._ray.shutdown()


# ----------------------------------------------------------------------------- the batch


@dataclasses.dataclass
class BatchResult:
    """What one invocation did: counts per outcome, the summary path, the seconds it took."""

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


def _default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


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
        KeyboardInterrupt: passed on after cancelling what had not started (partial folders
            are removed by the next run).
    """
    if backend not in BACKENDS:
        raise BatchError(f"unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    if retry < 0 or threads_per_task < 1 or (workers is not None and workers < 1):
        raise BatchError("retry must be ≥ 0, threads_per_task and workers ≥ 1")
    runs = Path(runs_dir).resolve()
    t0 = time.perf_counter()
    with _locked(runs):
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
        if only_failed:
            todo = [t for t in plan.tasks if state[t.id] == "failed"]
        else:
            todo = [t for t in plan.tasks if state[t.id] == "pending"]
        skipped = len(plan.tasks) - len(todo)
        prior_attempts = {t.id: int((found[t.id] or {}).get("attempts", 0)) for t in todo}
        for t in todo:
            state[t.id] = "pending"
        _log_line(
            runs,
            f"start: {len(todo)} task(s) to run, {skipped} skipped, backend {backend}, "
            f"{removed} partial folder(s) removed",
        )
        for t in todo:
            if on_event is not None:
                on_event("start", t, None)
        executed, failures = 0, []
        if todo:
            n_workers = workers or _default_workers()
            be: Any = (
                _LocalBackend(n_workers, threads_per_task)
                if backend == "local"
                else _RayBackend(n_workers, threads_per_task, address)
            )
            interrupted = True
            try:
                executed, failures = _schedule(
                    be, runs, todo, by_id, state, prior_attempts, retry, on_event
                )
                interrupted = False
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

    def finish(task: Task, result: dict[str, Any]) -> None:
        state[task.id] = result["status"]
        if result["status"] == "failed":
            failures.append((task.id, str(result.get("error"))))
            _log_line(runs, f"failed: {task.id}: {result.get('error')}")
        if on_event is not None:
            on_event(result["status"], task, result)

    while waiting or running:
        still = []
        for t in waiting:
            dep_states = [state.get(d, "done") for d in t.deps if d in by_id]
            if any(s == "failed" for s in dep_states):
                bad = next(d for d in t.deps if state.get(d) == "failed")
                err = read_result(runs / by_id[bad].out) or {}
                msg = f"DependencyFailed: {bad} failed ({err.get('error')})"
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
            executed += 1
            try:
                result = fut.result()
            except Exception as err:
                if not be.is_crash(err):
                    raise
                result = _record_failure(
                    runs,
                    t,
                    f"WorkerDied: the worker process ended abruptly ({_one_line(err)}); killed, "
                    "or out of memory",
                    prior_attempts[t.id] + attempts[t.id],
                )
                if be.crash_kills_all:  # the other tasks of the pool died with it: run again
                    for f2, t2 in list(running.items()):
                        running.pop(f2)
                        attempts[t2.id] -= 1  # not their fault: that attempt does not count
                        waiting.append(t2)
            if result["status"] == "failed" and attempts[t.id] <= retry:
                if on_event is not None:
                    on_event("retry", t, result)
                waiting.append(t)
                continue
            finish(t, result)
    return executed, failures


def _log_line(runs: Path, message: str) -> None:
    stamp = time.strftime("%Y-%m-%dT%H:%M:%S")
    with open(runs / "batch.log", "a", encoding="utf-8") as f:
        f.write(f"{stamp} {message}\n")


# ----------------------------------------------------------------------------- the summary


def read_plan(runs_dir: str | Path) -> dict[str, Any]:
    """``RUNS/plan.json`` as written by :func:`run_batch`.

    Raises:
        BatchError: missing or unreadable (not a RUNS folder of ``armtrack batch``).
    """
    p = Path(runs_dir) / "plan.json"
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise BatchError(
            f"{p} not found: {runs_dir} is not a RUNS folder of 'armtrack batch' (run "
            "'armtrack batch EXPERIMENT.yaml -o RUNS' first)"
        ) from None
    except (OSError, ValueError) as err:
        raise BatchError(f"{p}: unreadable ({err}); run the batch again to rewrite it") from None
    if doc.get("format") != "armtrack-batch-plan":
        raise BatchError(f"{p}: not an armtrack batch plan")
    return doc


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.6g}"
    if isinstance(v, list | dict):
        return json.dumps(v)
    return str(v)


def summary_rows(
    tasks: Sequence[Task], override_keys: Sequence[str], runs_dir: str | Path
) -> tuple[list[str], list[list[str]], list[list[str]]]:
    """The summary's header and rows, and the timing rows, from the run folders on disk.

    Returns:
        ``(summary header, summary rows, timing rows)``, rows sorted by run id; cells as text.
    """
    runs = Path(runs_dir)
    by_id = {t.id: t for t in tasks}
    header = ["run_id", *LABEL_COLUMNS, *override_keys, "status", *METRIC_COLUMNS, "error"]
    rows, timing = [], []
    cache: dict[str, dict[str, Any] | None] = {}

    def info_of(task: Task) -> dict[str, Any]:
        """A dependency's ``result.json`` "info" (read once: several runs share a scene)."""
        if task.id not in cache:
            cache[task.id] = read_result(runs / task.out)
        return dict((cache[task.id] or {}).get("info") or {})

    for t in sorted((t for t in tasks if t.kind == "track"), key=lambda t: t.id):
        result = read_result(runs / t.out)
        status = "pending" if result is None else result["status"]
        metrics: dict[str, Any] = {}
        if status == "done":
            with contextlib.suppress(OSError, ValueError):
                metrics = json.loads((runs / t.out / "metrics.json").read_text(encoding="utf-8"))
        row = [t.id, *(t.label.get(k) for k in LABEL_COLUMNS)]
        row += [t.label.get(k) for k in override_keys]
        row += [status, *(metrics.get(k) for k in METRIC_COLUMNS)]
        row.append((result or {}).get("error") if status == "failed" else None)
        rows.append([_cell(v) for v in row])
        info = dict((result or {}).get("info") or {})
        stage: dict[str, Any] = {}
        for d in t.deps:
            dep = by_id.get(d)
            if dep is None:
                continue
            dep_info = info_of(dep)
            if dep.kind == "clouds":
                stage["stereo_s"] = dep_info.get("stereo_s")
                stage["stereo_frames"] = dep_info.get("stereo_frames")
                for d2 in dep.deps:
                    r = by_id.get(d2)
                    if r is not None and r.kind == "render":
                        ri = info_of(r)
                        stage["render_s"] = ri.get("render_s")
                        stage["render_frames"] = ri.get("render_frames")
        fit_s, fit_frames = info.get("fit_s"), info.get("fit_frames")
        fps = fit_frames / fit_s if fit_s and fit_frames else None
        timing.append(
            [
                _cell(v)
                for v in (
                    t.id,
                    t.label.get("scene"),
                    t.label.get("setting"),
                    stage.get("render_s", 0.0),
                    stage.get("render_frames", 0),
                    stage.get("stereo_s"),
                    stage.get("stereo_frames"),
                    fit_s,
                    fit_frames,
                    fps,
                    (result or {}).get("attempts"),
                )
            ]
        )
    return header, rows, timing


def _write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[str]]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    with atomic_write(path) as f:
        f.write(buf.getvalue())


def write_summary(plan: Plan | Mapping[str, Any], runs_dir: str | Path) -> Path:
    """Write ``RUNS/summary.csv`` and ``RUNS/timings.csv`` from the run folders (atomically).

    ``plan`` is a :class:`armtrack.tracker.experiments.experiment.Plan` or the content of ``RUNS/plan.json``.
    The summary holds only deterministic values (labels, status, metrics, errors), so the same
    experiment gives the same file whatever the backend or the interruptions; the seconds go to
    ``timings.csv``.

    Returns:
        The path of ``summary.csv``.
    """
    runs = Path(runs_dir)
    if isinstance(plan, Plan):
        tasks, keys = list(plan.tasks), list(plan.override_keys)
    else:
        tasks = [Task.from_dict(d) for d in plan["tasks"]]
        keys = list(plan["override_keys"])
    header, rows, timing = summary_rows(tasks, keys, runs)
    _write_csv(runs / "summary.csv", header, rows)
    _write_csv(runs / "timings.csv", TIMING_COLUMNS, timing)
    return runs / "summary.csv"
