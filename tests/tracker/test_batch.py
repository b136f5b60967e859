"""Batch runs: local and Ray give the same summary, kill and resume, failures recorded, the CLI.

The experiment is tiny on purpose (two scenes × two settings, three frames each): the bundled
inverted-arm scene as rendered, and the reach motion rendered here through the 160×120 rig.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import Future
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from armtrack.cli import app
from armtrack.tracker.experiments import batch as batch_mod
from armtrack.tracker.experiments.batch import (
    BatchError,
    read_result,
    run_batch,
    task_state,
    write_summary,
)
from armtrack.tracker.experiments.experiment import load_experiment, plan_experiment

REPO = Path(__file__).resolve().parents[2]
INVERTED = REPO / "sample_scenes" / "inverted_arm"


def tiny_experiment(path: Path, scene_dir: Path = INVERTED) -> Path:
    doc = {
        "name": "tiny",
        "description": "two scenes × two settings",
        "scenes": [
            {"dir": str(scene_dir), "frames": "0:3"},
            {
                "file": str(REPO / "sample_scenes" / "reach" / "scene.yaml"),
                "set": {"rig": str(REPO / "configs" / "rigs" / "tiny.yaml"), "n_frames": 3},
            },
        ],
        "base_set": {"figures": False, "fit.max_iter": 6},
        "grid": {"fit.prior": ["none", "elbow"]},
    }
    path.write_text(yaml.safe_dump(doc), encoding="utf-8")
    return path


def _plan(exp: Path):  # type: ignore[no-untyped-def]
    return plan_experiment(load_experiment(exp), exp)


def _complete_folders(runs: Path) -> list[Path]:
    return [p for kind in ("scenes", "clouds", "runs") for p in (runs / kind).glob("[!.]*")]


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """An uninterrupted local run of the tiny experiment: (experiment file, RUNS folder)."""
    d = tmp_path_factory.mktemp("batch_ref")
    exp = tiny_experiment(d / "exp.yaml")
    res = run_batch(_plan(exp), d / "runs", workers=2, experiment_text=exp.read_text())
    assert res.runs == 4 and res.runs_done == 4 and res.failed == 0
    return exp, d / "runs"


def test_local_run_writes_every_run_and_skips_them_next_time(
    reference: tuple[Path, Path],
) -> None:
    exp, runs = reference
    plan = _plan(exp)
    for t in plan.tasks:
        assert task_state(runs, t) == "done"
        r = read_result(runs / t.out)
        assert r is not None and r["attempts"] == 1 and r["error"] is None
        assert (runs / t.out / "run.log").is_file()
    for t in plan.runs:
        poses = json.loads((runs / t.out / "poses.json").read_text())
        assert [p["frame"] for p in poses["frames"]] == [0, 1, 2]
        assert (runs / t.out / "metrics.json").is_file()
        assert (runs / t.out / "track_config.yaml").is_file()
    lines = (runs / "summary.csv").read_text().splitlines()
    assert lines[0].startswith("run_id,scene,motion,rig,noise_sigma,seed,setting,fit.prior,status")
    assert len(lines) == 5 and all(",done," in line for line in lines[1:])
    assert (runs / "timings.csv").read_text().count("\n") == 5
    before = (runs / "summary.csv").read_bytes()
    again = run_batch(plan, runs, workers=2)
    assert again.executed == 0 and again.skipped == len(plan.tasks)
    assert (runs / "summary.csv").read_bytes() == before
    assert not list(runs.glob("*/.*.partial-*"))


def test_inverted_arm_rows_hold_the_metrics(reference: tuple[Path, Path]) -> None:
    exp, runs = reference
    plan = _plan(exp)
    run = next(t for t in plan.runs if t.label["scene"] == "inverted_arm")
    metrics = json.loads((runs / run.out / "metrics.json").read_text())
    row = next(
        line.split(",")
        for line in (runs / "summary.csv").read_text().splitlines()
        if line.startswith(run.id)
    )
    header = (runs / "summary.csv").read_text().splitlines()[0].split(",")
    cell = dict(zip(header, row, strict=True))
    assert float(cell["wrist_error_mm_median"]) == pytest.approx(
        metrics["wrist_error_mm_median"], rel=1e-5
    )
    assert cell["motion"] == "inverted_arm" and cell["rig"] == "default"


@pytest.mark.slow
def test_ray_gives_the_same_summary(reference: tuple[Path, Path], tmp_path: Path) -> None:
    pytest.importorskip("ray")
    exp, runs = reference
    res = run_batch(_plan(exp), tmp_path / "runs", backend="ray", workers=2)
    assert res.runs_done == 4
    assert (tmp_path / "runs" / "summary.csv").read_bytes() == (runs / "summary.csv").read_bytes()


@pytest.mark.slow
def test_killed_batch_resumes_to_the_same_summary(
    reference: tuple[Path, Path], tmp_path: Path
) -> None:
    exp, ref_runs = reference
    runs = tmp_path / "runs"
    armtrack = Path(sys.executable).parent / "armtrack"
    cmd = [str(armtrack), "batch", str(exp), "-o", str(runs), "--workers", "1", "--no-report"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            done = [p for p in _complete_folders(runs) if (p / "result.json").is_file()]
            if len(done) >= 3:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the batch finished before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    # nothing looks complete that is not: every visible folder has its result
    for p in _complete_folders(runs):
        assert read_result(p) is not None, f"{p} has no result.json but looks complete"
    plan = _plan(exp)
    states = [task_state(runs, t) for t in plan.tasks]
    assert "pending" in states and "done" in states
    res = run_batch(plan, runs, workers=2)
    assert res.failed == 0 and res.executed == states.count("pending")
    assert (runs / "summary.csv").read_bytes() == (ref_runs / "summary.csv").read_bytes()
    assert not list(runs.glob("*/.*.partial-*"))


def _copy_scene(dst: Path, frames: range) -> Path:
    dst.mkdir(parents=True)
    for name in ("calibration.yaml", "scene.yaml", "truth.json"):
        shutil.copy(INVERTED / name, dst / name)
    for cam in (INVERTED / "images").iterdir():
        (dst / "images" / cam.name).mkdir(parents=True)
        for f in frames:
            shutil.copy(cam / f"{f:06d}.png", dst / "images" / cam.name / f"{f:06d}.png")
    return dst


def test_failures_are_recorded_retried_and_rerun_with_only_failed(tmp_path: Path) -> None:
    scene = _copy_scene(tmp_path / "scene", range(3))
    missing = scene / "images" / "cam1" / "000001.png"
    saved = missing.read_bytes()
    missing.unlink()
    exp = tiny_experiment(tmp_path / "exp.yaml", scene)
    plan = _plan(exp)
    runs = tmp_path / "runs"
    res = run_batch(plan, runs, workers=2, retry=1)
    assert res.runs_failed == 2 and res.runs_done == 2  # the other scene went on
    clouds = next(
        t for t in plan.tasks if t.kind == "clouds" and t.label["scene"] == "inverted_arm"
    )
    r = read_result(runs / clouds.out)
    assert r is not None and r["status"] == "failed" and r["attempts"] == 2
    assert "000001.png" in r["error"] and "Traceback" in r["traceback"]
    assert sorted(p.name for p in (runs / clouds.out).iterdir()) == ["result.json", "run.log"]
    rows = [line for line in (runs / "summary.csv").read_text().splitlines() if ",failed," in line]
    assert len(rows) == 2 and all("DependencyFailed" in line for line in rows)
    # failed tasks are not retried forever: a plain re-run leaves them alone
    assert run_batch(plan, runs, workers=2).executed == 0
    missing.write_bytes(saved)
    res = run_batch(plan, runs, workers=2, only_failed=True)
    assert res.executed == 3 and res.failed == 0 and res.runs_done == 4
    assert (runs / "summary.csv").read_text().count(",done,") == 4


def test_a_task_that_raises_mid_write_leaves_only_its_log_and_result(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def half_then_fail(spec, out, runs):  # type: ignore[no-untyped-def]
        (out / "poses.json").write_text('{"frames": [')
        raise RuntimeError("disk full")

    monkeypatch.setitem(batch_mod._RUNNERS, "track", half_then_fail)
    task = {"kind": "track", "id": "x", "out": "runs/x", "deps": [], "spec": {}, "label": {}}
    result = batch_mod.execute_task(task, str(tmp_path))
    assert result["status"] == "failed" and result["error"] == "RuntimeError: disk full"
    assert sorted(p.name for p in (tmp_path / "runs" / "x").iterdir()) == ["result.json", "run.log"]
    assert "disk full" in (tmp_path / "runs" / "x" / "run.log").read_text()
    assert not list((tmp_path / "runs").glob(".*"))


class _DyingBackend:
    """Runs tasks in-process, except that the first one 'kills its worker'."""

    crash_kills_all = True

    def __init__(self) -> None:
        self.calls: list[str] = []

    def submit(self, task, runs, attempt):  # type: ignore[no-untyped-def]
        fut: Future = Future()
        self.calls.append(task.id)
        if len(self.calls) == 1:
            fut.set_exception(BrokenProcessPool("worker died"))
        else:
            fut.set_result(batch_mod.execute_task(task.to_dict(), str(runs), 1, attempt))
        return fut

    def is_crash(self, err: BaseException) -> bool:
        return isinstance(err, BrokenProcessPool)


def test_a_dead_worker_is_recorded_and_retried(
    reference: tuple[Path, Path], tmp_path: Path
) -> None:
    exp, ref_runs = reference
    plan = _plan(exp)
    runs = tmp_path / "runs"
    runs.mkdir()
    for t in plan.tasks:  # reuse the reference's scenes and clouds; re-run the tracking only
        if t.kind != "track":
            shutil.copytree(ref_runs / t.out, runs / t.out)
    todo = list(plan.runs)
    state = {t.id: task_state(runs, t) for t in plan.tasks}
    be = _DyingBackend()
    _, failures = batch_mod._schedule(
        be, runs, todo, {t.id: t for t in plan.tasks}, state, dict.fromkeys(state, 0), 1, None
    )
    assert failures == [] and all(state[t.id] == "done" for t in todo)
    assert be.calls.count(be.calls[0]) == 2  # the task whose worker died ran again
    assert read_result(runs / todo[0].out)["attempts"] in (1, 2)  # type: ignore[index]
    write_summary(plan, runs)
    assert (runs / "summary.csv").read_bytes() == (ref_runs / "summary.csv").read_bytes()


def test_a_second_batch_on_the_same_folder_is_refused(
    reference: tuple[Path, Path], tmp_path: Path
) -> None:
    import fcntl

    exp, _ = reference
    runs = tmp_path / "runs"
    runs.mkdir()
    with open(runs / ".batch.lock", "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(BatchError, match="another armtrack batch"):
            run_batch(_plan(exp), runs)


def test_cli_dry_run_report_and_errors(reference: tuple[Path, Path], tmp_path: Path) -> None:
    exp, runs = reference
    cli = CliRunner()
    r = cli.invoke(app, ["batch", str(exp), "-o", str(tmp_path / "dry"), "--dry-run"])
    assert r.exit_code == 0, r.output
    assert "4 runs" in r.output and not (tmp_path / "dry").exists()
    before = (runs / "summary.csv").read_bytes()
    (runs / "summary.csv").unlink()
    r = cli.invoke(app, ["report", str(runs)])
    assert r.exit_code == 0, r.output
    assert (runs / "summary.csv").read_bytes() == before
    assert (runs / "report.md").is_file()
    r = cli.invoke(app, ["report", str(tmp_path / "nothing")])
    assert r.exit_code == 2 and "plan.json" in r.output
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nscenes: []\ngrid: {fit.prior: [none]}\n")
    r = cli.invoke(app, ["batch", str(bad), "-o", str(tmp_path / "bad")])
    assert r.exit_code == 2 and "no scene" in r.output
    assert not (tmp_path / "bad").exists()
    r = cli.invoke(app, ["batch", str(exp), "--backend", "slurm"])
    assert r.exit_code == 2 and "local or ray" in r.output


def _descendants(pid: int) -> list:  # type: ignore[type-arg]
    psutil = pytest.importorskip("psutil")
    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def _start_batch(tmp_path: Path, frames: str) -> tuple[subprocess.Popen, Path, Path]:  # type: ignore[type-arg]
    """`armtrack batch` on one scene folder and one setting, in its own session; returns once a
    worker is inside a task (a partial folder exists)."""
    doc = {
        "name": "stop",
        "scenes": [{"dir": str(INVERTED), "frames": frames}],
        "base_set": {"figures": False, "fit.max_iter": 6},
        "grid": {"fit.prior": ["none"]},
    }
    exp = tmp_path / "exp.yaml"
    exp.write_text(yaml.safe_dump(doc), encoding="utf-8")
    runs = tmp_path / "runs"
    armtrack = Path(sys.executable).parent / "armtrack"
    cmd = [str(armtrack), "batch", str(exp), "-o", str(runs), "--workers", "1", "--no-report"]
    proc = subprocess.Popen(
        cmd,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if list(runs.glob("*/.*.partial-*")):
            return proc, exp, runs
        time.sleep(0.02)
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    pytest.fail(f"the batch never started a task: {proc.communicate()[1].decode()[-2000:]}")


@pytest.mark.slow
def test_killing_the_batch_kills_its_workers(tmp_path: Path) -> None:
    # regression: after `kill -9` of `armtrack batch` its workers went on with their tasks
    psutil = pytest.importorskip("psutil")
    proc, _, _ = _start_batch(tmp_path, "0:40")
    children = _descendants(proc.pid)
    try:
        assert children, "the batch has no worker process"
        os.kill(proc.pid, signal.SIGKILL)  # the batch only: its workers must follow by themselves
        proc.wait(timeout=10)
        _, alive = psutil.wait_procs(children, timeout=5)
        assert not alive, f"workers outlived the batch: {[p.pid for p in alive]}"
    finally:
        for p in children:
            with contextlib.suppress(psutil.NoSuchProcess):
                p.kill()


@pytest.mark.slow
def test_sigterm_stops_the_batch_cleanly_and_it_resumes(tmp_path: Path) -> None:
    psutil = pytest.importorskip("psutil")
    proc, exp, runs = _start_batch(tmp_path, "0:3")
    children = _descendants(proc.pid)
    try:
        os.kill(proc.pid, signal.SIGTERM)
        assert proc.wait(timeout=20) == 143  # 128 + SIGTERM
        _, err = proc.communicate()
        assert "Traceback" not in err.decode() and "resume" in err.decode()
        _, alive = psutil.wait_procs(children, timeout=5)
        assert not alive, f"workers outlived the batch: {[p.pid for p in alive]}"
    finally:
        for p in children:
            with contextlib.suppress(psutil.NoSuchProcess):
                p.kill()
    assert "interrupted" in (runs / "batch.log").read_text()
    for p in _complete_folders(runs):
        assert read_result(p) is not None, f"{p} has no result.json but looks complete"
    plan = _plan(exp)
    pending = [t for t in plan.tasks if task_state(runs, t) == "pending"]
    assert pending
    res = run_batch(plan, runs, workers=1)
    assert res.failed == 0 and res.executed == len(pending) and res.runs_done == 1
    assert not list(runs.glob("*/.*.partial-*"))
