"""Batch faults: a killed worker, a full disk, a corrupt cache, a changed scene — and checksums.

The experiment is tiny on purpose: two copies (``sa``, ``sb``) of two frames of the bundled
inverted-arm scene × two settings = two cloud tasks and four runs. Most tests run the tasks in
this process (``_InlineBackend``, so a monkeypatched writer applies and no worker has to start);
the killed-worker test uses the real local pool.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import threading
import time
from collections.abc import Iterator
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import pytest
import yaml

import armtrack.fileio
from armtrack.fileio import sha256_file
from armtrack.tracker.experiments import batch as batch_mod
from armtrack.tracker.experiments.batch import read_result, run_batch, task_state
from armtrack.tracker.experiments.experiment import Plan, load_experiment, plan_experiment

REPO = Path(__file__).resolve().parents[2]
INVERTED = REPO / "sample_scenes" / "inverted_arm"
FRAMES = range(2)


class _InlineBackend:
    """Runs each task at once in this process (same task function as the real backends)."""

    name = "inline"
    crash_kills_all = False

    def __init__(self, workers: int, threads: int, fn: Any) -> None:
        self.threads, self._fn = threads, fn

    def submit(self, task: Any, runs: Path, attempt: int) -> Future:
        fut: Future = Future()
        fut.set_result(self._fn(task.to_dict(), str(runs), self.threads, attempt))
        return fut

    def is_crash(self, err: BaseException) -> bool:
        return False

    def close(self, cancel: bool = False) -> None:
        pass


@pytest.fixture
def inline(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(batch_mod, "LocalBackend", _InlineBackend)


def _copy_scene(dst: Path) -> Path:
    dst.mkdir(parents=True)
    for name in ("calibration.yaml", "scene.yaml", "truth.json"):
        shutil.copy(INVERTED / name, dst / name)
    for cam in sorted((INVERTED / "images").iterdir()):
        (dst / "images" / cam.name).mkdir(parents=True)
        for f in FRAMES:
            shutil.copy(cam / f"{f:06d}.png", dst / "images" / cam.name / f"{f:06d}.png")
    return dst


def _plan(exp: Path) -> Plan:
    return plan_experiment(load_experiment(exp), exp)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, Path, Path]]:
    """An uninterrupted batch of the tiny experiment: (experiment file, scenes folder, RUNS)."""
    d = tmp_path_factory.mktemp("faults_ref")
    scenes = d / "scenes"
    doc = {
        "name": "faults",
        "scenes": [
            {"dir": str(_copy_scene(scenes / "sa")), "name": "sa"},
            {"dir": str(_copy_scene(scenes / "sb")), "name": "sb"},
        ],
        "base_set": {"figures": False, "fit.max_iter": 6},
        "grid": {"fit.prior": ["none", "elbow"]},
    }
    exp = d / "exp.yaml"
    exp.write_text(yaml.safe_dump(doc), encoding="utf-8")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(batch_mod, "LocalBackend", _InlineBackend)
        res = run_batch(_plan(exp), d / "runs", workers=1)
    assert res.runs_done == 4 and res.failed == 0
    yield exp, scenes, d / "runs"


def _copy_runs(ref: Path, dst: Path, kinds: tuple[str, ...] = ("clouds", "runs")) -> Path:
    dst.mkdir()
    for kind in kinds:
        shutil.copytree(ref / kind, dst / kind)
    return dst


def _summary(runs: Path) -> str:
    return (runs / "summary.csv").read_text(encoding="utf-8")


def _ids(plan: Plan, kind: str, scene: str) -> set[str]:
    return {t.id for t in plan.tasks if t.kind == kind and t.label["scene"] == scene}


def test_results_record_checksums_and_an_unchanged_batch_reuses_every_task(
    reference: tuple[Path, Path, Path], tmp_path: Path, inline: None
) -> None:
    exp, scenes, ref = reference
    plan = _plan(exp)
    run = plan.runs[0]
    r = read_result(ref / run.out)
    assert r is not None and r["transient"] is False
    sums = r["checksums"]
    assert sums["algorithm"] == "sha256"
    inputs = sums["inputs"]
    assert set(inputs) == {
        "config",
        "scene.yaml",
        "calibration.yaml",
        "truth.json",
        "images",
        "clouds",
    }
    scene = scenes / run.label["scene"]
    assert inputs["scene.yaml"]["sha256"] == sha256_file(scene / "scene.yaml")
    assert inputs["images"]["files"] == 4 * len(FRAMES) and inputs["clouds"]["files"] == 2
    assert sums["outputs"]["poses.json"] == sha256_file(ref / run.out / "poses.json")
    assert "result.json" not in sums["outputs"] and "run.log" not in sums["outputs"]
    clouds = read_result(ref / plan.tasks[0].out)
    assert clouds is not None and set(clouds["checksums"]["inputs"]) == {
        "config",
        "calibration.yaml",
        "images",
    }
    assert set(clouds["checksums"]["outputs"]) == {"000000.ply", "000001.ply"}
    # re-invoked with nothing changed (files touched, not edited): nothing runs again
    runs = _copy_runs(ref, tmp_path / "runs")
    for p in [*runs.rglob("*"), *scenes.rglob("*")]:
        os.utime(p, (time.time() + 60, time.time() + 60))
    again = run_batch(plan, runs)
    assert again.executed == 0 and again.rerun == [] and again.skipped == len(plan.tasks)
    assert _summary(runs) == _summary(ref)


def test_a_killed_worker_is_recorded_and_the_resume_runs_only_it(
    reference: tuple[Path, Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    exp, _, ref = reference
    plan = _plan(exp)
    runs = _copy_runs(ref, tmp_path / "runs")
    for t in plan.runs:  # the two runs of scene sa are to do, by two real worker processes
        if t.label["scene"] == "sa":
            shutil.rmtree(runs / t.out)
    killed: list[tuple[str, int]] = []
    stop = threading.Event()

    def kill_the_first_run() -> None:
        while not stop.is_set() and not killed:
            for p in (runs / "runs").glob(".*.partial-*"):
                task_id, rest = p.name[1:].rsplit(".partial-", 1)
                pid = int(rest.split("-", 1)[0])
                os.kill(pid, signal.SIGKILL)
                killed.append((task_id, pid))
                break
            time.sleep(0.005)

    killer = threading.Thread(target=kill_the_first_run, daemon=True)
    killer.start()
    try:
        res = run_batch(plan, runs, workers=2)
    finally:
        stop.set()
        killer.join(5)
    assert len(killed) == 1
    dead_id, pid = killed[0]
    assert res.runs_failed == 1 and res.runs_done == 3  # the others finished
    assert res.failures[0][0] == dead_id
    r = read_result(runs / "runs" / dead_id)
    assert r is not None and r["status"] == "failed" and r["transient"] is True
    assert r["error"].startswith("WorkerDied") and f"pid {pid}, killed by SIGKILL" in r["error"]
    assert not list(runs.glob("*/.*.partial-*"))
    monkeypatch.setattr(batch_mod, "LocalBackend", _InlineBackend)  # the resume's choice
    again = run_batch(plan, runs)
    assert again.executed == 1 and [i for i, _ in again.rerun] == [dead_id]
    assert "failure was the machine's" in again.rerun[0][1]
    assert again.runs_done == 4 and _summary(runs) == _summary(ref)


def test_a_full_disk_fails_that_run_and_leaves_nothing_that_looks_complete(
    reference: tuple[Path, Path, Path],
    tmp_path: Path,
    inline: None,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    exp, _, ref = reference
    plan = _plan(exp)
    victim = plan.runs[1]
    runs = _copy_runs(ref, tmp_path / "runs", ("clouds",))
    real_write_json = armtrack.fileio.write_json

    def full_disk(path: Any, data: Any) -> None:
        if Path(path).name == "poses.json" and f".{victim.id}.partial-" in str(path):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        real_write_json(path, data)

    monkeypatch.setattr(armtrack.fileio, "write_json", full_disk)
    res = run_batch(plan, runs)
    assert res.runs_failed == 1 and res.runs_done == 3
    r = read_result(runs / victim.out)
    assert r is not None and r["transient"] is True
    assert r["error"].startswith("OSError: [Errno 28] No space left on device")
    assert sorted(p.name for p in (runs / victim.out).iterdir()) == ["result.json", "run.log"]
    assert not list(runs.glob("*/.*.partial-*"))
    monkeypatch.setattr(armtrack.fileio, "write_json", real_write_json)
    again = run_batch(plan, runs)
    assert again.executed == 1 and [i for i, _ in again.rerun] == [victim.id]
    assert _summary(runs) == _summary(ref)


def test_a_task_that_cannot_even_record_its_failure_leaves_no_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # regression: an OSError while publishing escaped execute_task and stopped the whole batch
    def disk_full(*args: Any) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setitem(batch_mod._RUNNERS, "track", disk_full)
    monkeypatch.setattr(batch_mod, "_publish", disk_full)
    task = {"kind": "track", "id": "x", "out": "runs/x", "deps": [], "spec": {}, "label": {}}
    result = batch_mod.execute_task(task, str(tmp_path))
    assert result["status"] == "failed" and result["recorded"] is False
    assert "No space left on device" in result["error"] and result["transient"] is True
    assert list((tmp_path / "runs").iterdir()) == []  # no folder, no partial: it is pending


def test_a_corrupt_cached_cloud_is_refused_and_rebuilt(
    reference: tuple[Path, Path, Path], tmp_path: Path, inline: None
) -> None:
    exp, _, ref = reference
    plan = _plan(exp)
    runs = _copy_runs(ref, tmp_path / "runs")
    (cloud_id,) = _ids(plan, "clouds", "sa")
    ply = runs / "clouds" / cloud_id / "000001.ply"
    ply.write_bytes(ply.read_bytes()[: ply.stat().st_size // 2])
    # a run never reads it: InputError naming the file (checked before the tracker starts)
    probe = {**plan.runs[0].to_dict(), "out": "runs/probe"}
    assert probe["label"]["scene"] == "sa"
    r = batch_mod.execute_task(probe, str(runs))
    assert r["status"] == "failed" and r["error"].startswith("InputError")
    assert str(ply) in r["error"] and "does not match the checksum" in r["error"]
    shutil.rmtree(runs / "runs" / "probe")
    # the next invocation finds it by checksum, rebuilds it and re-runs what used it
    res = run_batch(plan, runs)
    why = dict(res.rerun)
    assert set(why) == {cloud_id, *_ids(plan, "track", "sa")} and res.executed == 3
    assert why[cloud_id] == f"clouds/{cloud_id}/000001.ply does not match its checksum " + (
        "(a corrupt or edited output)"
    )
    assert f"rerun: {cloud_id}: clouds/{cloud_id}/000001.ply" in (runs / "batch.log").read_text()
    assert sha256_file(ply) == sha256_file(ref / "clouds" / cloud_id / "000001.ply")
    assert _summary(runs) == _summary(ref)


def test_a_changed_scene_reruns_exactly_its_runs(
    reference: tuple[Path, Path, Path], tmp_path: Path, inline: None
) -> None:
    exp, scenes, ref = reference
    plan = _plan(exp)
    runs = _copy_runs(ref, tmp_path / "runs")
    scene_yaml = scenes / "sa" / "scene.yaml"
    png = scenes / "sb" / "images" / "cam1" / "000001.png"
    saved_yaml, saved_png = scene_yaml.read_bytes(), png.read_bytes()
    try:
        scene_yaml.write_bytes(saved_yaml + b"# edited after the run\n")
        res = run_batch(plan, runs)
        assert dict(res.rerun) == dict.fromkeys(
            _ids(plan, "track", "sa"), "scene.yaml changed since the run"
        )
        assert res.executed == 2 and res.failed == 0
        assert "scene.yaml changed since the run" in (runs / "batch.log").read_text()
        assert _summary(runs) == _summary(ref)
        # a truncated image in the user's scene folder: that scene's clouds fail, naming it
        png.write_bytes(saved_png[:200])
        res = run_batch(plan, runs)
        (cloud_id,) = _ids(plan, "clouds", "sb")
        assert dict(res.rerun)[cloud_id] == "images changed since the run"
        assert res.executed == 1 and res.runs_failed == 2  # its runs: DependencyFailed
        r = read_result(runs / "clouds" / cloud_id)
        assert r is not None and r["error"].startswith("InputError") and str(png) in r["error"]
        assert r["transient"] is False
        for t in plan.runs:
            if t.label["scene"] == "sb":
                assert read_result(runs / t.out)["error"].startswith("DependencyFailed")  # type: ignore[index]
        assert run_batch(plan, runs).executed == 0  # the same broken input: left alone
        png.write_bytes(saved_png)  # fixed: the plain resume runs them again
        res = run_batch(plan, runs)
        assert dict(res.rerun)[cloud_id] == "images changed since it failed"
        assert res.executed == 3 and res.runs_done == 4
        assert all(task_state(runs, t) == "done" for t in plan.tasks)
        assert _summary(runs) == _summary(ref)
    finally:
        scene_yaml.write_bytes(saved_yaml)
        png.write_bytes(saved_png)


def test_a_result_without_checksums_is_not_reused(
    reference: tuple[Path, Path, Path], tmp_path: Path, inline: None
) -> None:
    exp, _, ref = reference
    plan = _plan(exp)
    runs = _copy_runs(ref, tmp_path / "runs")
    run = plan.runs[0]
    doc = json.loads((runs / run.out / "result.json").read_text())
    del doc["checksums"]
    (runs / run.out / "result.json").write_text(json.dumps(doc))
    res = run_batch(plan, runs)
    assert res.rerun == [
        (run.id, "its result.json records no checksums (written by an older armtrack)")
    ]
    assert _summary(runs) == _summary(ref)


def test_a_corrupt_cached_image_is_refused_naming_it_and_its_render_runs_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from armtrack.tracker.experiments.experiment import Task
    from armtrack.tracker.experiments.runners import reuse_problem

    png = (INVERTED / "images" / "cam0" / "000000.png").read_bytes()

    def render(spec: Any, out: Path, runs: Path) -> dict[str, Any]:
        (out / "images" / "cam0").mkdir(parents=True)
        (out / "images" / "cam0" / "000000.png").write_bytes(png)
        return {}

    monkeypatch.setitem(batch_mod._RUNNERS, "render", render)
    monkeypatch.setitem(batch_mod._RUNNERS, "clouds", lambda spec, out, runs: {})
    scene = Task("render", "s", "scenes/s", (), {"scene": {}, "frames": [0]}, {})
    clouds = Task("clouds", "c", "clouds/c", ("s",), {"scene_dir": "scenes/s", "frames": [0]}, {})
    assert batch_mod.execute_task(scene.to_dict(), str(tmp_path))["status"] == "done"
    cached = tmp_path / "scenes" / "s" / "images" / "cam0" / "000000.png"
    cached.write_bytes(png[:100])
    r = batch_mod.execute_task(clouds.to_dict(), str(tmp_path))
    assert r["status"] == "failed" and r["error"].startswith("InputError")
    assert str(cached) in r["error"] and "rebuilds scenes/s" in r["error"]
    done = read_result(tmp_path / "scenes" / "s")
    assert done is not None
    assert reuse_problem(tmp_path, scene, done) == (
        "scenes/s/images/cam0/000000.png does not match its checksum (a corrupt or edited output)"
    )
