"""Sessions fitted in worker processes (:mod:`armtrack.tracker.service.workers`) over real HTTP:
poses bit for bit as in-process, expiry drops the worker's state, a killed worker answers a
clear error and is replaced, shutdown lets a running fit finish, a bad session body is answered
by the server while the worker fits, ``armtrack serve --fit-nice`` reaches the workers.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import httpx
import numpy as np
import pytest

from . import test_service as _svc
from .test_fit import T_SCENE
from .test_service import BAD_SESSIONS, NODELAY, _clouds, _in_process, serving
from .test_service_security import FakeClock

model_path, model = _svc.model_path, _svc.model  # the module-scoped fixtures of test_service

SESSION = {"T_world_thorax": T_SCENE.tolist(), "config": ["fit.max_iter=6"]}


def _client(url: str) -> httpx.Client:
    return httpx.Client(
        base_url=url, timeout=60, transport=httpx.HTTPTransport(socket_options=NODELAY)
    )


def _wait(cond, what: str, timeout_s: float = 30.0) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, what
        time.sleep(0.02)


def test_a_session_in_a_worker_process_tracks_bit_for_bit_as_in_process(model) -> None:  # type: ignore[no-untyped-def]
    from armtrack.tracker.service import create_app

    app = create_app({"quick": model}, fit_workers=1, fit_processes=1, threads=1, warm_lookup=False)
    clouds = _clouds(3, seed=70)
    with serving(app) as (url, _), _client(url) as c:
        assert c.get("/healthz").json()["fit_processes"] == 1
        s = c.post("/v1/sessions", json=SESSION).json()
        frames, got = f"/v1/sessions/{s['id']}/frames", []
        raw = {"content-type": "application/octet-stream", "x-dtype": "float64"}
        for i, cloud in enumerate(clouds):
            if i < 2:
                r = c.post(frames, json={"points": cloud.tolist(), "frame": i})
            else:  # a raw cloud, the torso pose in a header
                head = {
                    **raw,
                    "x-shape": f"{len(cloud)},3",
                    "x-t-world-thorax": json.dumps(T_SCENE.tolist()),
                }
                body = cloud.astype("<f8").tobytes()
                bad = c.post(frames, content=body, headers=head)  # no ?frame=
                assert bad.status_code == 422 and "frame: required" in bad.json()["detail"]
                bad = c.post(
                    f"{frames}?frame={i}",
                    content=body,
                    headers={**head, "x-shape": f"{len(cloud) * 3},1"},
                )
                assert bad.status_code == 422 and "X-Shape N,3" in bad.json()["detail"]
                r = c.post(f"{frames}?frame={i}", content=body, headers=head)
            assert r.status_code == 200, r.text
            got.append(r.json()["pose"])
        pid = app.state.fit_pool.pids()[0]
        assert pid is not None and pid != os.getpid()
    want = _in_process(model, s["config"], clouds)
    for a, b in zip(got, want, strict=True):
        a.pop("fit_time_s"), b.pop("fit_time_s")
        assert a == b  # every other number, bit for bit (the JSON of both)


def test_an_idle_session_is_dropped_from_its_worker(model) -> None:  # type: ignore[no-untyped-def]
    from armtrack.tracker.service import create_app

    clock = FakeClock()
    app = create_app(
        {"quick": model}, fit_workers=1, fit_processes=1, session_idle_s=30, clock=clock,
        warm_lookup=False,
    )  # fmt: skip
    with serving(app) as (url, _), _client(url) as c:
        pool = app.state.fit_pool
        kept, gone = (c.post("/v1/sessions", json=SESSION).json()["id"] for _ in range(2))
        assert sorted(pool.worker_sessions(0)) == sorted([kept, gone])
        clock.advance(20)
        assert c.get(f"/v1/sessions/{kept}").status_code == 200  # its idle clock restarts
        clock.advance(15)
        assert c.get(f"/v1/sessions/{gone}").status_code == 410
        _wait(lambda: pool.worker_sessions(0) == [kept], "the expired session's state stayed")
        assert c.delete(f"/v1/sessions/{kept}").status_code == 200
        _wait(lambda: pool.worker_sessions(0) == [], "the deleted session's state stayed")


def test_a_killed_worker_answers_410_for_its_sessions_and_is_replaced(model) -> None:  # type: ignore[no-untyped-def]
    from armtrack.tracker.service import create_app

    app = create_app({"quick": model}, fit_workers=1, fit_processes=1, warm_lookup=False)
    cloud = _clouds(1, seed=80)[0].tolist()
    with serving(app) as (url, _), _client(url) as c:
        pool = app.state.fit_pool
        sid = c.post("/v1/sessions", json=SESSION).json()["id"]
        old = pool.pids()[0]
        os.kill(old, signal.SIGKILL)
        _wait(lambda: pool.pids()[0] not in (None, old), "the worker was not restarted")
        r = c.post(f"/v1/sessions/{sid}/frames", json={"points": cloud, "frame": 0})
        assert r.status_code == 410, r.text
        assert "fit worker process stopped" in r.json()["detail"]
        assert "create a new one" in r.json()["detail"]
        s2 = c.post("/v1/sessions", json=SESSION)
        assert s2.status_code == 201, s2.text
        frames = f"/v1/sessions/{s2.json()['id']}/frames"
        r = c.post(frames, json={"images": {"cam0": "aGVsbG8="}, "frame": 0})  # the worker's 422
        assert r.status_code == 422 and "without a calibration" in r.json()["detail"]
        r = c.post(frames, json={"points": cloud, "frame": 0})
        assert r.status_code == 200, r.text


def test_a_worker_killed_mid_fit_answers_503(model) -> None:  # type: ignore[no-untyped-def]
    from armtrack.tracker.service.workers import FitPool, WorkerLost
    from armtrack.tracker.stages import track_config

    pool = FitPool(1, {"quick": model}, track_config(None))
    try:
        s = pool.create({**SESSION, "limits": None}, {*SESSION, "limits"})
        big = np.concatenate(_clouds(1, seed=85) * 200)  # seconds of fitting

        def kill_when_sent() -> None:
            _wait(lambda: s.busy_sent(), "the fit was not sent")
            os.kill(pool.pids()[0], signal.SIGKILL)

        killer = threading.Thread(target=kill_when_sent)
        killer.start()
        with pytest.raises(WorkerLost) as err:
            s.fit_frame(0, big, None, None)
        killer.join()
        assert err.value.status == 503 and "state is lost" in err.value.message
        _wait(lambda: pool.pids()[0] is not None and s.worker.failed is None, "no restart")
        s2 = pool.create({**SESSION, "limits": None}, {*SESSION, "limits"})
        assert s2.fit_frame(0, _clouds(1, seed=86)[0], None, None)["frame"] == 0
    finally:
        pool.close()


def test_shutdown_lets_a_running_fit_finish(model) -> None:  # type: ignore[no-untyped-def]
    from armtrack.tracker.service.workers import FitPool
    from armtrack.tracker.stages import track_config

    pool = FitPool(1, {"quick": model}, track_config(None))
    s = pool.create({**SESSION, "limits": None}, {*SESSION, "limits"})
    cloud = _clouds(1, seed=90)[0]
    out: dict[str, object] = {}

    def fit() -> None:
        out["result"] = s.fit_frame(0, cloud, None, None)

    t = threading.Thread(target=fit)
    t.start()
    _wait(lambda: s.busy_sent(), "the fit was not sent")
    pool.close()  # returns after the fit: the stop is queued behind it
    t.join(30)
    result = out["result"]
    assert isinstance(result, dict) and result["frame"] == 0 and s.last_frame == 0
    assert not s.worker.proc.is_alive()
    with pytest.raises(Exception, match="shutting down"):
        pool.create(dict(SESSION), set(SESSION))
    np.testing.assert_equal(len(result["pose"]["shoulder_quaternion_wxyz"]), 4)


BAD_UPPER = [
    ("upper body", {"tracker": "upper", "body": {}}, 422, "tracker=arm"),
    ("upper sizes", {"tracker": "upper", "sizes": {"bogus_mm": 1}}, 422, "sizes"),
    ("upper config", {"tracker": "upper", "config": ["track.fit.nope=1"]}, 422, "config"),
    ("upper calibration", {"tracker": "upper", "calibration": "names: [a]\n"}, 422, "calibration"),
]


def test_bad_session_bodies_are_answered_while_the_worker_fits(model) -> None:  # type: ignore[no-untyped-def]
    """Issue 17: the checks of a new session run in the server, not behind the worker's fits."""
    from armtrack.tracker.service import create_app

    app = create_app(
        {"quick": model, "copy": model}, fit_workers=1, fit_processes=1, fit_nice=3,
        warm_lookup=False,
    )  # fmt: skip
    entered, release = threading.Event(), threading.Event()
    out: dict[str, object] = {}
    with serving(app) as (url, _), _client(url) as c:
        pool = app.state.fit_pool
        worker = pool.workers[0]
        pid = pool.pids()[0]
        own = os.getpriority(os.PRIO_PROCESS, 0)
        assert os.getpriority(os.PRIO_PROCESS, pid) == min(19, own + 3)  # create_app(fit_nice=3)
        if hasattr(os, "SCHED_IDLE"):  # create_app(fit_idle=True), the default
            assert os.sched_getscheduler(pid) == os.SCHED_IDLE
        sid = c.post("/v1/sessions", json=SESSION).json()["id"]
        exchange = worker._exchange

        def held_fit(job):  # type: ignore[no-untyped-def]
            if job.msg[0] == "fit":  # the worker is busy with this fit until released
                entered.set()
                release.wait(60)
            return exchange(job)

        worker._exchange = held_fit
        cloud = _clouds(1, seed=95)[0].tolist()

        def fit() -> None:
            out["r"] = c.post(f"/v1/sessions/{sid}/frames", json={"points": cloud, "frame": 0})

        t = threading.Thread(target=fit)
        t.start()
        try:
            assert entered.wait(30), "the fit did not reach the worker"
            held = time.monotonic()
            for case, extra, status, needle in BAD_SESSIONS + BAD_UPPER:
                t0 = time.monotonic()
                body = (
                    extra
                    if "tracker" in extra
                    else {"T_world_thorax": SESSION["T_world_thorax"], **extra}
                )
                r = c.post("/v1/sessions", json=body, timeout=10)
                assert time.monotonic() - t0 < 5.0, case
                assert r.status_code == status and needle in r.json()["detail"], (case, r.text)
            assert t.is_alive()  # the frame is still held in the worker
            assert time.monotonic() - held < 30.0
        finally:
            release.set()
            t.join(60)
        r = out["r"]
        assert isinstance(r, httpx.Response) and r.status_code == 200, r
        assert pool.worker_sessions(0) == [sid]  # no bad body reached the worker
        assert c.get("/healthz").json()["sessions"] == 1


def test_lower_priority_without_the_idle_class_only_renices() -> None:
    """``idle=False``: the normal class at the given niceness (in a child, which it changes)."""
    import multiprocessing as mp

    from armtrack.tracker.service.workers import lower_priority

    def child(q, idle):  # type: ignore[no-untyped-def]
        lower_priority(2, idle)
        q.put((os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, 0)))

    if not hasattr(os, "SCHED_IDLE"):
        pytest.skip("no idle scheduling class on this platform")
    ctx = mp.get_context("fork")
    own = os.getpriority(os.PRIO_PROCESS, 0)
    for idle, policy in ((False, os.SCHED_OTHER), (True, os.SCHED_IDLE)):
        q = ctx.Queue()
        p = ctx.Process(target=child, args=(q, idle))
        p.start()
        got = q.get(timeout=30)
        p.join(30)
        assert got == (policy, min(19, own + 2)), (idle, got)


def test_cli_serve_fit_nice_reaches_create_app(monkeypatch: pytest.MonkeyPatch) -> None:
    import inspect
    import re

    import uvicorn
    from typer.testing import CliRunner

    import armtrack.tracker.service as service
    from armtrack.cli import app

    calls: list[dict[str, object]] = []
    monkeypatch.setattr(service, "create_app", lambda *a, **kw: calls.append(kw) or object())
    monkeypatch.setattr(uvicorn, "run", lambda *a, **kw: None)
    monkeypatch.delenv("ARMTRACK_TOKEN", raising=False)
    base = ["serve", "--port", "0", "--no-access-log"]
    r = CliRunner().invoke(app, [*base, "--fit-nice", "5"])
    assert r.exit_code == 0, r.output
    assert calls[-1]["fit_nice"] == 5 and calls[-1]["fit_idle"] is True
    r = CliRunner().invoke(app, [*base, "--no-fit-idle"])
    assert r.exit_code == 0 and calls[-1]["fit_idle"] is False, r.output
    r = CliRunner().invoke(app, base)
    assert r.exit_code == 0, r.output
    assert "fit_nice" not in calls[-1]  # create_app's default
    n = len(calls)
    for bad in ("-1", "20", "x"):
        r = CliRunner().invoke(app, [*base, "--fit-nice", bad])
        assert r.exit_code == 2 and "--fit-nice" in r.output, (bad, r.output)
    assert len(calls) == n
    default = inspect.signature(service.app.create_app).parameters["fit_nice"].default
    text = CliRunner().invoke(app, ["serve", "--help"], env={"COLUMNS": "240"}).output
    text = re.sub(r"[\s│]+", " ", text)
    assert "limit checks keep their latency" in text
    assert f"default: create_app's fit_nice ({default})" in text
