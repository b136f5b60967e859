"""The tracking service's defences over real HTTP: bearer tokens, session lifetimes and caps,
access logs, graceful shutdown.

Servers run in a background thread on a free loopback port (as in ``test_service``); session
lifetimes use an injected clock, advanced by the tests, never sleeps.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from . import test_service as _svc
from .test_fit import T_SCENE
from .test_service import NODELAY, _free_socket, serving

model_path, model = _svc.model_path, _svc.model  # the module-scoped fixtures of test_service

ALICE = "alice-token-0123456789"
BOB = "bob-token-0123456789abcd"
TOKENS = {ALICE: "alice", BOB: "bob"}
SESSION = {"T_world_thorax": T_SCENE.tolist(), "limits": None}


class FakeClock:
    """Monotonic seconds that move only when a test says so."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


def _client(base_url: str, token: str | None = None) -> httpx.Client:
    headers = {} if token is None else {"Authorization": f"Bearer {token}"}
    return httpx.Client(
        base_url=base_url,
        timeout=60,
        headers=headers,
        transport=httpx.HTTPTransport(socket_options=NODELAY),
    )


@pytest.fixture(scope="module")
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture(scope="module")
def secured(model, clock: FakeClock) -> Iterator[str]:  # type: ignore[no-untyped-def]
    """Tokens of alice and bob; sessions: lifetime 100 s, idle 30 s, 2 per client, 3 in all."""
    from armtrack.tracker.service import create_app

    app = create_app(
        {"quick": model},
        fit_workers=1,
        tokens=TOKENS,
        max_sessions=3,
        max_sessions_per_client=2,
        session_ttl_s=100.0,
        session_idle_s=30.0,
        clock=clock,
        warm_lookup=False,
    )
    with serving(app) as (url, _):
        yield url


def _detail(r: httpx.Response) -> str:
    body = r.json()
    assert set(body) == {"detail"} and isinstance(body["detail"], str), body
    return body["detail"]


# -------------------------------------------------------------------------- authentication
def test_healthz_is_open_and_everything_else_needs_a_token(secured: str) -> None:
    with _client(secured) as anon:
        assert anon.get("/healthz").status_code == 200
        for method, path in (
            ("POST", "/v1/limits/check"),
            ("POST", "/v1/limits/project"),
            ("POST", "/v1/sessions"),
            ("GET", "/v1/sessions/abc"),
            ("DELETE", "/v1/sessions/abc"),
            ("POST", "/v1/sessions/abc/frames"),
            ("GET", "/openapi.json"),
            ("GET", "/docs"),
        ):
            r = anon.request(method, path, json={"quaternions": [[1, 0, 0, 0]]})
            assert r.status_code == 401, (method, path)
            assert r.headers["www-authenticate"] == "Bearer"
            assert "Authorization: Bearer" in _detail(r)
        for header in (f"Basic {ALICE}", "Bearer", f"Token {ALICE}", ALICE):
            r = anon.get("/v1/sessions/abc", headers={"Authorization": header})
            assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer", header
    wrong = ALICE[:-1] + "X"
    with _client(secured, wrong) as c:
        r = c.post("/v1/limits/check", json={"quaternions": [[1, 0, 0, 0]]})
        assert r.status_code == 401
        assert r.headers["www-authenticate"] == 'Bearer error="invalid_token"'
        assert wrong not in r.text and ALICE not in r.text
    for token in (ALICE, BOB):
        with _client(secured, token) as c:
            r = c.post("/v1/limits/check", json={"quaternions": [[1, 0, 0, 0]]})
            assert r.status_code == 200 and r.json()["n"] == 1
            assert c.get("/openapi.json").status_code == 200


def test_token_files_and_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from armtrack.errors import InputError
    from armtrack.tracker.cli.serve import service_tokens
    from armtrack.tracker.service.security import parse_tokens, read_token_file

    f = tmp_path / "tokens.txt"
    f.write_text(f"# lab tokens\n\nalice:{ALICE}\n{BOB}\n", encoding="utf-8")
    assert read_token_file(f) == {ALICE: "alice", BOB: ""}
    monkeypatch.setenv("ARMTRACK_TOKEN", f"  {BOB}\n")
    assert service_tokens(None) == {BOB: ""}
    assert service_tokens(f) == {ALICE: "alice", BOB: ""}  # the file wins
    monkeypatch.delenv("ARMTRACK_TOKEN")
    assert service_tokens(None) == {}
    for text, needle in (
        ("short", "at least 16"),
        (f"{ALICE}\n{ALICE}\n", "given twice"),
        ("# only a comment\n", "no token found"),
    ):
        with pytest.raises(InputError, match=needle) as err:
            parse_tokens(text, "tokens.txt")
        assert ALICE not in str(err.value) and "short" not in str(err.value)
    with pytest.raises(InputError, match="cannot read"):
        read_token_file(tmp_path / "missing.txt")


def test_serve_refuses_a_public_address_without_a_token(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from typer.testing import CliRunner

    from armtrack.cli import app
    from armtrack.tracker.service.security import is_loopback

    assert all(map(is_loopback, ("127.0.0.1", "localhost", "::1", "[::1]", "127.1.2.3")))
    assert not any(map(is_loopback, ("0.0.0.0", "::", "192.168.1.4", "example.org")))
    monkeypatch.delenv("ARMTRACK_TOKEN", raising=False)
    for host in ("0.0.0.0", "192.168.1.4"):
        r = CliRunner().invoke(app, ["serve", "--host", host, "--port", "0"])
        assert r.exit_code == 2, r.output
        assert "non-loopback" in r.output and "ARMTRACK_TOKEN" in r.output
        assert len(r.output.strip().splitlines()) == 1
    bad = tmp_path / "bad.txt"
    bad.write_text("tooshort\n", encoding="utf-8")
    r = CliRunner().invoke(app, ["serve", "--token-file", str(bad), "--port", "0"])
    assert r.exit_code == 2 and "at least 16" in r.output and "tooshort" not in r.output


# ------------------------------------------------------------------------ session lifetimes
def _open(c: httpx.Client) -> str:
    r = c.post("/v1/sessions", json=SESSION)
    assert r.status_code == 201, r.text
    return r.json()["id"]


def test_sessions_expire_when_idle_and_at_their_lifetime(secured: str, clock: FakeClock) -> None:
    with _client(secured, ALICE) as c:
        sid = _open(c)
        for _ in range(2):  # each request restarts the idle clock
            clock.advance(29)
            assert c.get(f"/v1/sessions/{sid}").status_code == 200
        clock.advance(30)
        r = c.get(f"/v1/sessions/{sid}")
        assert r.status_code == 410 and "idle for more than 30 s" in _detail(r)
        assert "POST /v1/sessions" in _detail(r)
        assert c.delete(f"/v1/sessions/{sid}").status_code == 410  # stays gone
        r = c.get("/v1/sessions/never-created")
        assert r.status_code == 404 and "never created" in _detail(r)

        sid = _open(c)
        for _ in range(3):
            clock.advance(25)
            assert c.get(f"/v1/sessions/{sid}").status_code == 200
        clock.advance(26)  # 101 s > the lifetime of 100 s, though never idle for 30
        r = c.post(f"/v1/sessions/{sid}/frames", json={"points": [[0, 0, 0]], "frame": 0})
        assert r.status_code == 410 and "lifetime of 100 s" in _detail(r)
        sid = _open(c)
        assert c.delete(f"/v1/sessions/{sid}").status_code == 200
        assert c.get(f"/v1/sessions/{sid}").status_code == 404  # deleted, not expired


class _Fake:
    def __init__(self, sid: str, busy: bool = False) -> None:
        self.id, self.busy = sid, busy


def test_store_sweep_and_busy_sessions() -> None:
    from armtrack.tracker.service import ServiceError, SessionStore
    from armtrack.tracker.service.sessions import RETRY_BACKOFF_S

    clock = FakeClock()
    store = SessionStore(4, per_client=2, ttl_s=100, idle_s=30, clock=clock)
    a, b, busy = _Fake("a"), _Fake("b"), _Fake("busy", busy=True)
    store.add(a, "x")  # type: ignore[arg-type]
    clock.advance(10)
    store.add(b, "y")  # type: ignore[arg-type]
    store.add(busy, "x")  # type: ignore[arg-type]
    clock.advance(25)
    assert store.sweep() == ["a"] and len(store) == 2
    clock.advance(500)
    assert store.sweep() == ["b"] and len(store) == 1  # a fit in progress never expires
    with pytest.raises(ServiceError) as err:
        store.get("a")
    assert err.value.status == 410
    with pytest.raises(ServiceError) as err:
        store.add(_Fake("c"), "x")  # type: ignore[arg-type]
        store.add(_Fake("d"), "x")  # type: ignore[arg-type]
    assert err.value.status == 429 and err.value.headers["Retry-After"] == "30"
    store.remove("c")
    store.add(_Fake("e", busy=True), "x")  # type: ignore[arg-type]
    with pytest.raises(ServiceError) as err:
        store.add(_Fake("f"), "x")  # type: ignore[arg-type]
    assert err.value.headers["Retry-After"] == str(RETRY_BACKOFF_S)  # all busy: fixed back-off
    busy.busy = False  # the fit ended: past its lifetime, it expires at the next look
    with pytest.raises(ServiceError) as err:
        store.get("busy")
    assert err.value.status == 410 and "lifetime" in err.value.message
    for bad in ({"ttl_s": 0}, {"idle_s": float("nan")}, {"per_client": 0}):
        with pytest.raises(ValueError):
            SessionStore(4, **bad)  # type: ignore[arg-type]


def test_the_server_sweeps_expired_sessions(model) -> None:  # type: ignore[no-untyped-def]
    from armtrack.tracker.service import create_app

    clock = FakeClock()
    app = create_app(
        {"quick": model}, fit_workers=1, session_idle_s=30, clock=clock, sweep_interval_s=0.02,
        warm_lookup=False,
    )  # fmt: skip
    with serving(app) as (url, _), _client(url) as c:
        sid = _open(c)
        assert c.get("/healthz").json()["sessions"] == 1
        clock.advance(31)
        deadline = time.monotonic() + 10
        while c.get("/healthz").json()["sessions"] != 0:  # no request touched it: the sweep did
            assert time.monotonic() < deadline, "the sweep did not run"
            time.sleep(0.02)
        assert c.get(f"/v1/sessions/{sid}").status_code == 410


# ------------------------------------------------------------------------ session ownership
def test_a_session_is_invisible_to_other_clients(secured: str, clock: FakeClock) -> None:
    with _client(secured, ALICE) as alice, _client(secured, BOB) as bob:
        sid = _open(alice)
        never = bob.get("/v1/sessions/never-created")
        assert never.status_code == 404
        for method, path, kw in (
            ("GET", f"/v1/sessions/{sid}", {}),
            ("DELETE", f"/v1/sessions/{sid}", {}),
            ("POST", f"/v1/sessions/{sid}/frames", {"json": {"points": [[0, 0, 0]], "frame": 0}}),
        ):
            r = bob.request(method, path, **kw)
            assert r.status_code == 404, (method, r.text)  # 404 as never created: not 403
            assert _detail(r) == _detail(never).replace("never-created", sid)
        info = alice.get(f"/v1/sessions/{sid}").json()  # untouched by bob's requests
        assert info["frames"] == 0 and info["last_frame"] is None
        clock.advance(31)  # idle past 30 s: the owner is told it expired, others still 404
        assert bob.get(f"/v1/sessions/{sid}").status_code == 404
        assert alice.get(f"/v1/sessions/{sid}").status_code == 410
        assert bob.delete(f"/v1/sessions/{sid}").status_code == 404


def test_store_ownership() -> None:
    from armtrack.tracker.service import ServiceError, SessionStore

    clock = FakeClock()
    store = SessionStore(4, per_client=1, ttl_s=100, idle_s=30, clock=clock)
    a = _Fake("a")
    store.add(a, "token:alice")  # type: ignore[arg-type]
    assert store.get("a", "token:alice") is a and store.get("a") is a  # None: any client
    for call in (store.get, store.remove):
        with pytest.raises(ServiceError) as err:
            call("a", "token:bob")
        assert err.value.status == 404 and "never created" in err.value.message
    store.add(_Fake("b"), "token:bob")  # type: ignore[arg-type]  # bob's cap is his own
    with pytest.raises(ServiceError) as err:
        store.add(_Fake("c"), "token:alice")  # type: ignore[arg-type]
    assert err.value.status == 429 and "Retry-After" in err.value.headers
    clock.advance(31)
    with pytest.raises(ServiceError) as err:
        store.get("a", "token:bob")
    assert err.value.status == 404
    with pytest.raises(ServiceError) as err:
        store.remove("a", "token:alice")
    assert err.value.status == 410
    assert store.sweep() == ["b"] and len(store) == 0


# ----------------------------------------------------------------------------- session caps
def test_per_client_and_global_caps_answer_429_with_retry_after(
    secured: str, clock: FakeClock
) -> None:
    with _client(secured, ALICE) as alice, _client(secured, BOB) as bob:
        a1 = _open(alice)
        clock.advance(10)
        a2 = _open(alice)
        r = alice.post("/v1/sessions", json=SESSION)
        assert r.status_code == 429 and "for this client (2 open)" in _detail(r)
        assert r.headers["retry-after"] == "20"  # a1 idles out first: 30 - 10 s
        clock.advance(5)
        r = alice.post("/v1/sessions", json=SESSION)
        assert r.headers["retry-after"] == "15"
        b1 = _open(bob)  # bob has his own allowance...
        r = bob.post("/v1/sessions", json=SESSION)
        assert r.status_code == 429 and "too many sessions (3 open)" in _detail(
            r
        )  # ...not the server's
        assert r.headers["retry-after"] == "15"
        assert alice.delete(f"/v1/sessions/{a1}").status_code == 200
        b2 = _open(bob)
        for c, sid in ((alice, a2), (bob, b1), (bob, b2)):
            assert c.delete(f"/v1/sessions/{sid}").status_code == 200


# ------------------------------------------------------------------------------ access logs
def test_access_log_is_one_json_line_per_request_without_secrets(
    secured: str, caplog: pytest.LogCaptureFixture
) -> None:
    from armtrack.tracker.service.security import ACCESS_LOGGER

    with caplog.at_level(logging.INFO, logger=ACCESS_LOGGER):
        with _client(secured, ALICE) as c:
            sid = _open(c)
            c.get(f"/v1/sessions/{sid}?secret=query")
            c.delete(f"/v1/sessions/{sid}")
            c.post("/v1/limits/check", json={"quaternions": [[1, 0, 0, 0]]})
        with _client(secured, "not-a-valid-token-at-all") as c:
            c.get("/v1/sessions/abc")
        # the server thread logs a request after its answer is sent: wait for the fifth line
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            if sum(r.name == ACCESS_LOGGER for r in caplog.records) >= 5:
                break
            time.sleep(0.01)
    records = [r for r in caplog.records if r.name == ACCESS_LOGGER]
    lines = [json.loads(r.getMessage()) for r in records]
    assert [(x["method"], x["path"], x["status"]) for x in lines] == [
        ("POST", "/v1/sessions", 201),
        ("GET", "/v1/sessions/{session_id}", 200),
        ("DELETE", "/v1/sessions/{session_id}", 200),
        ("POST", "/v1/limits/check", 200),
        ("GET", "(unmatched)", 401),
    ]
    assert [x["session"] for x in lines] == [sid, sid, sid, None, None]
    assert [x["client"] for x in lines[:4]] == ["token:alice"] * 4
    assert lines[4]["client"] == "addr:127.0.0.1"
    for x in lines:
        assert set(x) == {"time", "method", "path", "status", "duration_ms", "client", "session"}
        assert x["duration_ms"] >= 0 and x["time"].endswith("Z")
    text = "\n".join(r.getMessage() for r in records)
    assert ALICE not in text and "not-a-valid-token" not in text and "secret" not in text
    assert "quaternions" not in text


# ------------------------------------------------------------------------- graceful shutdown
def test_shutdown_finishes_a_running_fit(model, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    from armtrack.tracker.service import create_app
    from armtrack.tracker.service.sessions import Session

    started, release = threading.Event(), threading.Event()

    def slow_fit(self, frame, points, images, T, budget=None):  # type: ignore[no-untyped-def]
        started.set()
        assert release.wait(30)
        self.frames, self.last_frame = self.frames + 1, frame
        return {"session": self.id, "frame": frame, "pose": None}

    monkeypatch.setattr(Session, "fit_frame", slow_fit)
    app = create_app({"quick": model}, fit_workers=1, fit_processes=0, warm_lookup=False)
    result: dict[str, object] = {}
    with serving(app, timeout_graceful_shutdown=30) as (url, server), _client(url) as c:
        sid = _open(c)

        def post() -> None:
            with _client(url) as cl:
                r = cl.post(f"/v1/sessions/{sid}/frames", json={"points": [[0, 0, 0]], "frame": 0})
                result["status"], result["body"] = r.status_code, r.json()

        poster = threading.Thread(target=post)
        poster.start()
        assert started.wait(30)
        server.should_exit = True  # type: ignore[attr-defined]
        deadline = time.monotonic() + 10
        while True:  # wait until the server has stopped accepting connections
            try:
                with _client(url) as probe:
                    probe.get("/healthz", timeout=1)
            except httpx.TransportError:
                break
            assert time.monotonic() < deadline, "the server kept accepting connections"
            time.sleep(0.02)
        release.set()
        poster.join(30)
    assert result == {"status": 200, "body": {"session": sid, "frame": 0, "pose": None}}


# ---------------------------------------------------------------------------- body timeout
def _raw_post(url: str, head_extra: str, parts: list[bytes], pause_s: float) -> tuple[int, bytes]:
    """POST /v1/limits/check over a raw socket: the headers, then ``parts`` ``pause_s`` apart;
    (status, everything the server sent until it closed or 5 s passed)."""
    import socket

    host, port = url.rsplit("/", 1)[-1].split(":")
    with socket.create_connection((host, int(port)), timeout=5) as s:
        s.sendall(
            f"POST /v1/limits/check HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            f"{head_extra}\r\n".encode()
        )
        for part in parts:
            time.sleep(pause_s)
            try:
                s.sendall(part)
            except (BrokenPipeError, ConnectionResetError):  # it answered and closed: read it
                break
        data = b""
        while b"\r\n\r\n" not in data or len(data.partition(b"\r\n\r\n")[2]) < _length(data):
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    return int(data.split(b" ", 2)[1]), data


def _length(response: bytes) -> int:
    head = response.partition(b"\r\n\r\n")[0].decode("latin-1").lower()
    return next(
        int(v)
        for k, _, v in (h.partition(":") for h in head.split("\r\n"))
        if k == "content-length"
    )


def test_a_stalled_or_slow_body_answers_408_and_the_server_goes_on(model) -> None:  # type: ignore[no-untyped-def]
    from armtrack.tracker.service import create_app

    app = create_app({"quick": model}, fit_workers=1, warm_lookup=False, body_timeout_s=0.5)
    body = json.dumps({"quaternions": [[1.0, 0.0, 0.0, 0.0]]}).encode()
    with serving(app) as (url, _), _client(url) as c:
        t0 = time.monotonic()
        status, data = _raw_post(url, f"Content-Length: {len(body)}\r\n", [body[:10]], 0.0)
        assert status == 408 and b"within 0.5 s" in data and b"connection: close" in data
        assert time.monotonic() - t0 < 4
        # a body that keeps coming but takes longer than the budget in all
        fives = [body[i : i + 5] for i in range(0, len(body), 5)]  # 8 pieces, 0.1 s apart
        status, _ = _raw_post(url, f"Content-Length: {len(body)}\r\n", fives, 0.1)
        assert status == 408
        # chunked and stalled after the first chunk
        status, _ = _raw_post(url, "Transfer-Encoding: chunked\r\n", [b'4\r\n{"qu\r\n'], 0.0)
        assert status == 408
        # a slow body within the budget is answered
        pieces = [body[i : i + 8] for i in range(0, len(body), 8)]
        status, data = _raw_post(url, f"Content-Length: {len(body)}\r\n", pieces, 0.02)
        assert status == 200 and b'"n":1,"inside":[' in data
        assert c.get("/healthz").status_code == 200
    with pytest.raises(ValueError, match="body_timeout_s"):
        create_app({}, body_timeout_s=0.0, warm_lookup=False)


# ------------------------------------------------------------------------------ body limits
def test_body_limits_are_per_endpoint(model) -> None:  # type: ignore[no-untyped-def]
    from armtrack.tracker.service import create_app

    app = create_app(
        {"quick": model},
        max_request_bytes=256 * 1024,
        max_limits_bytes=64 * 1024,
        max_session_bytes=8 * 1024,
        fit_workers=1,
        warm_lookup=False,
    )
    with serving(app) as (url, _), _client(url) as c:
        limits = c.get("/healthz").json()["body_limits"]
        assert limits == {
            "/v1/limits/check": 64 * 1024,
            "/v1/limits/project": 64 * 1024,
            "/v1/sessions": 8 * 1024,
            "/v1/sessions/{session_id}/frames": 256 * 1024,
        }
        pad = {"content-type": "application/json"}
        for path, size, option, limit in (
            ("/v1/sessions", 10_000, "--max-session-mb", 8 * 1024),
            ("/v1/limits/check", 100_000, "--max-limits-mb", 64 * 1024),
            ("/v1/limits/project", 100_000, "--max-limits-mb", 64 * 1024),
            ("/v1/sessions/x/frames", 300_000, "--max-request-mb", 256 * 1024),
        ):
            r = c.post(path, content=b" " * size, headers=pad)
            assert r.status_code == 413, path
            d = _detail(r)
            assert f"the limit of {path} is {limit} bytes" in d and option in d, d

        def chunks() -> Iterator[bytes]:
            for _ in range(4):
                yield b" " * 4096

        r = c.post("/v1/sessions", content=chunks(), headers=pad)
        assert r.status_code == 413 and "streamed" in _detail(r) and "/v1/sessions" in _detail(r)
        # under their own limits, bodies bigger than another endpoint's pass
        r = c.post("/v1/sessions/x/frames", content=b" " * 100_000, headers=pad)
        assert r.status_code == 404
        assert c.post("/v1/sessions", json=SESSION).status_code == 201
    with pytest.raises(ValueError, match="max_session_bytes"):
        create_app({}, max_session_bytes=10, warm_lookup=False)
    with pytest.raises(ValueError, match="fit_timeout_s"):
        create_app({}, fit_timeout_s=0, warm_lookup=False)


# ------------------------------------------------------------------------------ fit budget
def test_a_fit_past_its_budget_answers_504_and_leaves_the_session(
    model, monkeypatch: pytest.MonkeyPatch
) -> None:  # type: ignore[no-untyped-def]
    from armtrack.tracker.fitting.sequence import SequenceTracker
    from armtrack.tracker.service import create_app

    from .test_service import _clouds, _in_process, _same_pose

    gate = threading.Event()
    gate.set()
    step = SequenceTracker.step

    def gated_step(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        assert gate.wait(60)
        return step(self, *args, **kwargs)

    monkeypatch.setattr(SequenceTracker, "step", gated_step)
    clouds = _clouds(2, seed=50)
    app = create_app(
        {"quick": model}, fit_workers=1, fit_processes=0, fit_timeout_s=3.0, warm_lookup=False
    )
    with serving(app) as (url, _), _client(url) as c:
        s = c.post("/v1/sessions", json={**SESSION, "config": ["fit.max_iter=4"]}).json()
        frames = f"/v1/sessions/{s['id']}/frames"
        assert c.post(frames, json={"points": clouds[0].tolist(), "frame": 0}).status_code == 200
        before = c.get(f"/v1/sessions/{s['id']}").json()
        gate.clear()
        r = c.post(frames, json={"points": clouds[1].tolist(), "frame": 1})
        assert r.status_code == 504
        d = _detail(r)
        assert "budget of 3 s" in d and "unchanged (still at frame 0)" in d
        assert c.get(f"/v1/sessions/{s['id']}").json() == {**before, "busy": True}
        gate.set()  # the abandoned fit ends; its result is dropped
        deadline = time.monotonic() + 30
        while (info := c.get(f"/v1/sessions/{s['id']}").json())["busy"]:
            assert time.monotonic() < deadline, "the abandoned fit did not end"
            time.sleep(0.02)
        assert info == before
        r = c.post(frames, json={"points": clouds[1].tolist(), "frame": 1})
        assert r.status_code == 200, r.text
        want = _in_process(None, s["config"], clouds)
        _same_pose(r.json()["pose"], want[1])


# ------------------------------------------------------------------------------------- CLI
@pytest.mark.slow
def test_cli_serve_with_a_token_logs_json_lines(model_path: Path) -> None:
    import os
    import subprocess
    import sys

    exe = Path(sys.executable).with_name("armtrack")
    sock = _free_socket()
    port = sock.getsockname()[1]
    sock.close()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "ARMTRACK_TOKEN": ALICE}
    cmd = [str(exe), "serve", "--port", str(port), "--limits", str(model_path)]
    proc = subprocess.Popen(
        [*cmd, "--log-level", "warning", "--session-idle-s", "5"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        with _client(f"http://127.0.0.1:{port}") as anon:
            while True:
                try:
                    assert anon.get("/healthz").status_code == 200
                    break
                except httpx.TransportError:
                    assert proc.poll() is None and time.monotonic() < deadline, "no answer"
                    time.sleep(0.1)
            assert anon.get("/v1/sessions/x").status_code == 401
        with _client(f"http://127.0.0.1:{port}", ALICE) as c:
            assert c.get("/v1/sessions/x").status_code == 404
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=30)
    lines = [json.loads(x) for x in err.splitlines() if x.startswith("{")]
    assert [(x["path"], x["status"]) for x in lines] == [
        ("/healthz", 200),
        ("(unmatched)", 401),
        ("/v1/sessions/{session_id}", 404),
    ]
    assert ALICE not in err and "authentication bearer token" in err


# -------------------------------------------------------------------------------- load test
def test_the_load_test_machinery(model_path: Path, tmp_path: Path) -> None:
    """benchmarks/bench_service_load.py for 3 s with one client of each role in two client
    processes, against a server in this process: every answer as expected (the processes'
    tallies merged), the JSON complete."""
    import importlib.util
    import sys

    import cv2
    import torch

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_service_load.py"
    saved_path, saved_threads = list(sys.path), (torch.get_num_threads(), cv2.getNumThreads())
    try:
        spec = importlib.util.spec_from_file_location("bench_service_load", path)
        assert spec is not None and spec.loader is not None
        bench = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = bench  # its dataclass looks its module up
        spec.loader.exec_module(bench)
        out = tmp_path / "load.json"
        args = bench.parse_args(
            ["--seconds", "3", "--clients", "4", "--frames", "2", "--think-s", "0.05",
             "--rss-every", "1", "--server", "thread", "--model", str(model_path),
             "--client-processes", "2", "--out", str(out)]
        )  # fmt: skip
        bench.load_test(args)
        log = tmp_path / "server.log"
        line = '{{"path": "{}", "status": {}, "duration_ms": {}, "client": "token:client-{:02d}"}}'
        log.write_text(
            "armtrack serve: models load\n"
            + "\n".join(
                line.format(*r)
                for r in [
                    ("/v1/limits/check", 200, 3.0, 0),  # check clients: 0, 4, 5, 7 (mod 8)
                    ("/v1/limits/check", 200, 5.0, 4),
                    ("/v1/limits/check", 200, 900.0, 3),  # a slow client: not counted
                    ("/v1/limits/check", 422, 800.0, 0),  # an error: not counted
                    ("/v1/sessions", 201, 700.0, 1),
                ]
            ),
            encoding="utf-8",
        )
        srv = bench.server_side_check_latency(log, 8)
        assert srv is not None and srv["count"] == 2 and srv["p50_ms"] == 4.0
        assert srv["p99_ms"] == pytest.approx(4.98)
    finally:
        sys.path[:] = saved_path
        sys.modules.pop("bench_service_load", None)
        sys.modules.pop("bench_service", None)
        torch.set_num_threads(saved_threads[0])
        cv2.setNumThreads(saved_threads[1])
    doc = json.loads(out.read_text(encoding="utf-8"))
    assert {"kinds", "responses_5xx", "rss_mb", "rss", "poses", "targets", "machine"} <= set(doc)
    assert doc["responses_5xx"] == 0 and doc["unexpected"] == [] and doc["check_mismatches"] == 0
    assert doc["roles"] == {"check": 1, "track": 1, "bad": 1, "slow": 1}
    kinds = doc["kinds"]
    for kind in ("limits/check raw10k", "session frame (cloud)", "session of another client",
                 "oversized frame, chunked (own session)", "slow send (body dripped)"):  # fmt: skip
        assert kinds[kind]["count"] >= 1, kind
        assert set(kinds[kind]) >= {"status", "p50_ms", "p95_ms", "p99_ms"}
    assert kinds["session of another client"]["status"] == {
        "404": kinds["session of another client"]["count"]
    }
    assert any(k.startswith("malformed:") for k in kinds) and any(
        k.startswith("oversized:") for k in kinds
    )
    assert doc["poses"]["identical"] and doc["poses"]["frames_compared"] >= 2
    assert len(doc["rss_mb"]) >= 2 and doc["rss"]["max_mb"] > 0
