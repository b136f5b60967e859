# size: one self-contained script (fixture, four client roles, server, report) run as is.
"""Load test of the tracking service: many concurrent clients over real HTTP on loopback.

Starts ``armtrack serve`` (``--server subprocess``, the default) or a uvicorn server in a
thread of this process (``--server thread``) on a free loopback port with one bearer token per
client, one torch thread and a 1 MiB limit on the limit queries, then runs ``--clients`` (32)
client threads (httpx, ``TCP_NODELAY``) for ``--seconds`` (180), spread over
``--client-processes`` (4) spawned processes that start together: in one process the clients'
own interpreter lock would add to the latencies they measure.
Client ``i`` plays role ``ROLES[i % 8]``:

* **check**: ``POST /v1/limits/check`` with ``--n`` (10,000) random quaternions as raw float32
  (``application/octet-stream`` + ``X-Shape``); every answer is compared with
  ``model.contains`` in this process.
* **track**: a session per round (the scene's calibration, its torso placement from
  ``scene.yaml``, no initial pose), ``--frames`` (6) point clouds of ``sample_scenes/inverted_arm``
  (computed here by stereo once, sent as raw float32, ``--cloud-body json`` as JSON), ``GET`` of the session, one request for it with
  another client's token (must answer 404), ``DELETE``. Every frame's pose is compared with the
  same clouds tracked in this process by the same tracker (:func:`armtrack.tracker.stages.make_tracker`).
* **bad**: malformed bodies (broken JSON, NaN, non-unit quaternions, a wrong ``X-Shape``, a wrong
  content type, non-UTF-8, a bad calibration, no or a wrong token, an unknown session) and
  oversized ones (by ``Content-Length`` and chunked, on each endpoint): each must get its 4xx.
* **slow**: a body dripped a few bytes at a time over ~2 s, and a big answer (10,000
  quaternions with distances and field values) read a few kB at a time.

Each client waits ``--think-s`` (0.1 s, ±50 % seeded jitter) between requests. Every
``--rss-every`` seconds the server's resident memory is read from ``/proc/PID/status``, and
that of its fit worker processes together (``--server subprocess``). ``--roles check`` (a
comma-separated subset) leaves the other roles' clients idle: the check latency without the
rest of the load.
Prints a table (requests, statuses and p50/p95/p99 latency per kind, and the checks' latency as
the server's access log times it; 5xx; RSS over time; pose differences) and writes
``results/bench_service_load.json``; the server's stderr (its JSON access log) goes to
``results/bench_service_load.server.log``. Targets (reported, not asserted): no 5xx,
p99 of ``limits/check`` ≤ 50 ms, RSS flat after the first minute, identical poses.

Usage::

    python benchmarks/bench_service_load.py [--seconds 180] [--clients 32] [--client-processes 4]
        [--think-s 0.1] [--n 10000] [--frames 6] [--server subprocess|thread] [--model MODEL.json]
        [--roles check,track,bad,slow] [--cloud-body raw|json]
        [--out results/bench_service_load.json]

Without ``--model``, the model of ``benchmarks/bench_service.py`` is used (fitted and cached
once when there is none).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import select
import socket
import subprocess
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import orjson

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from armtrack.fileio import write_json  # noqa: E402

SCENE = REPO / "sample_scenes" / "inverted_arm"
ROLES = ("check", "track", "bad", "slow", "check", "check", "track", "check")
LIMITS_MB = 1.0  # --max-limits-mb of the server: the oversized checks send more
REQUEST_MB = 4.0  # --max-request-mb (frames)
NODELAY = [(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)]
POSE_KEYS = ("shoulder_quaternion_wxyz", "elbow_flexion_deg", "elbow_mm", "wrist_mm", "cost")


# ----------------------------------------------------------------------------------- fixture
@dataclass
class Fixture:
    """What the clients send and what they must get back (built before the load starts)."""

    raw: bytes  # (n, 4) float32 quaternions
    n: int
    inside: np.ndarray  # model.contains of what the server decodes from ``raw``
    calibration: str
    T: list[list[float]]
    frames: list[tuple[bytes, dict[str, str], str]]  # (body, headers, query) per frame
    reference: list[dict[str, Any]]  # in-process poses of those frames


def build_fixture(
    model_path: Path, n: int, n_frames: int, cloud_body: str = "raw"
) -> tuple[Fixture, Any]:
    """The request bodies, the expected check answers and the in-process reference poses.

    ``cloud_body``: ``raw`` sends each frame's cloud as float32 (``application/octet-stream``,
    ``X-Shape: N,3``, ``?frame=``), ``json`` as ``{"points", "frame"}``; the reference tracks
    the points as the server decodes them."""
    import cv2
    import torch

    from armtrack.limits.rotations import random_quaternion
    from armtrack.tracker.fitting.body import ArmBody
    from armtrack.tracker.sensing.cameras import read_calibration
    from armtrack.tracker.sensing.pointcloud import frame_point_cloud
    from armtrack.tracker.service.parse import as_orientations
    from armtrack.tracker.stages import load_limits_model, make_tracker, track_config
    from armtrack.tracker.synthetic.scene import load_scene
    from armtrack.tracker.synthetic.scene_dir import SceneDir

    model = load_limits_model(model_path)
    g = torch.Generator().manual_seed(0)
    q32 = random_quaternion(n, generator=g, dtype=torch.float64).numpy().astype("<f4")
    served = as_orientations(q32.astype(np.float64), "body")  # as the server reads the body
    inside = model.contains(torch.from_numpy(served)).numpy()

    sd = SceneDir(SCENE)
    rig = read_calibration(sd.calibration_yaml)
    cams = sorted({c for pair in rig.pairs for c in pair})
    cfg = track_config(None)  # the base config of `armtrack serve` without --config
    T = np.asarray(load_scene(sd.scene_yaml).T_world_thorax, dtype=np.float64)
    frames, clouds = sd.frames(cams[0])[:n_frames], []
    for f in frames:
        imgs = {
            c: cv2.cvtColor(cv2.imread(str(sd.image_path(c, f))), cv2.COLOR_BGR2RGB) for c in cams
        }
        clouds.append(np.asarray(frame_point_cloud(imgs, rig, cfg.stereo).points, np.float64))
    bodies, served_clouds = [], []
    for f, cloud in zip(frames, clouds, strict=True):
        if cloud_body == "raw":
            raw = cloud.astype("<f4").tobytes()
            head = {"content-type": "application/octet-stream", "x-shape": f"{len(cloud)},3"}
            bodies.append((raw, head, f"?frame={int(f)}"))
            pts = np.frombuffer(raw, "<f4").reshape(-1, 3).astype(np.float64)  # as served
        else:
            body = orjson.dumps(
                {"points": cloud, "frame": int(f)}, option=orjson.OPT_SERIALIZE_NUMPY
            )
            bodies.append((body, {"content-type": "application/json"}, ""))
            pts = np.asarray(orjson.loads(body)["points"], dtype=np.float64)  # as the server parses
        served_clouds.append(pts)
    viewpoints = np.stack([c.center_mm for c in rig.cameras])
    tracker = make_tracker(ArmBody(), cfg.fit, model, viewpoints_mm=viewpoints)
    reference = []
    for f, pts in zip(frames, served_clouds, strict=True):
        reference.append(tracker.step(int(f), pts, T).to_dict())
    fx = Fixture(
        raw=q32.tobytes(),
        n=n,
        inside=inside,
        calibration=sd.calibration_yaml.read_text(encoding="utf-8"),
        T=T.tolist(),
        frames=bodies,
        reference=reference,
    )
    return fx, model


def pose_difference(got: dict[str, Any], want: dict[str, Any]) -> float:
    """Largest absolute difference over the pose's numbers (inf when a value or the fit's
    status, initialisation or iteration count differs in kind)."""
    for k in ("status", "init", "iterations", "frame"):
        if got.get(k) != want.get(k):
            return float("inf")
    worst = 0.0
    for k in POSE_KEYS:
        a, b = np.asarray(got[k], dtype=np.float64), np.asarray(want[k], dtype=np.float64)
        if a.shape != b.shape:
            return float("inf")
        worst = max(worst, float(np.max(np.abs(a - b))) if a.size else 0.0)
    return worst


# ---------------------------------------------------------------------------------- recorder
class Recorder:
    """Thread-safe tallies: latency and status per request kind, surprises, pose differences."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.seconds: dict[str, list[float]] = defaultdict(list)
        self.status: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
        self.unexpected: list[str] = []
        self.check_mismatches = 0
        self.pose_diff = 0.0
        self.frames_compared = 0
        self.sessions_compared = 0

    def add(self, kind: str, status: int | str, seconds: float, ok: bool = True) -> None:
        with self.lock:
            self.seconds[kind].append(seconds)
            self.status[kind][str(status)] += 1
            if not ok and len(self.unexpected) < 50:
                self.unexpected.append(f"{kind}: got {status}")

    def export(self) -> dict[str, Any]:
        """The tallies as plain data (sent back by a client process)."""
        with self.lock:
            return {
                "seconds": dict(self.seconds),
                "status": {k: dict(v) for k, v in self.status.items()},
                "unexpected": list(self.unexpected),
                "check_mismatches": self.check_mismatches,
                "pose_diff": self.pose_diff,
                "frames_compared": self.frames_compared,
                "sessions_compared": self.sessions_compared,
            }

    def merge(self, d: dict[str, Any]) -> None:
        """Add another recorder's :meth:`export`."""
        with self.lock:
            for kind, secs in d["seconds"].items():
                self.seconds[kind].extend(secs)
            for kind, st in d["status"].items():
                for code, n in st.items():
                    self.status[kind][code] += n
            self.unexpected.extend(d["unexpected"][: max(0, 50 - len(self.unexpected))])
            self.check_mismatches += d["check_mismatches"]
            self.pose_diff = max(self.pose_diff, d["pose_diff"])
            self.frames_compared += d["frames_compared"]
            self.sessions_compared += d["sessions_compared"]

    def summary(self) -> dict[str, Any]:
        out = {}
        for kind in sorted(self.seconds):
            a = np.asarray(self.seconds[kind]) * 1e3
            out[kind] = {
                "count": int(a.size),
                "status": dict(sorted(self.status[kind].items())),
                **{f"p{p}_ms": round(float(np.percentile(a, p)), 2) for p in (50, 95, 99)},
                "max_ms": round(float(a.max()), 2),
            }
        return out


# ------------------------------------------------------------------------------- raw sockets
def _read_response(sock: socket.socket, chunk: int = 65536, pause_s: float = 0.0) -> int:
    """Read one HTTP/1.1 response (Content-Length framed) ``chunk`` bytes at a time, waiting
    ``pause_s`` between reads; its status."""
    data = b""
    while b"\r\n\r\n" not in data:
        part = sock.recv(chunk)
        if not part:
            raise ConnectionError("closed before the response headers")
        data += part
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    length = 0
    for line in lines[1:]:
        k, _, v = line.partition(":")
        if k.strip().lower() == "content-length":
            length = int(v)
    while len(body) < length:
        if pause_s:
            time.sleep(pause_s)
        part = sock.recv(chunk)
        if not part:
            raise ConnectionError("closed before the end of the response body")
        body += part
    return status


def raw_request(
    addr: tuple[str, int],
    head: bytes,
    parts: Iterator[bytes],
    pause_s: float = 0.0,
    read_chunk: int = 65536,
    read_pause_s: float = 0.0,
) -> int:
    """Send ``head`` then the body ``parts`` (``pause_s`` apart; stops as soon as the server
    answers, as a 413 may come before the body is sent) and read the answer; its status."""
    with socket.create_connection(addr, timeout=60) as s:
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.sendall(head)
        for part in parts:
            if select.select([s], [], [], pause_s)[0]:
                break  # the server has answered already
            try:
                s.sendall(part)
            except (BrokenPipeError, ConnectionResetError):
                break
        return _read_response(s, read_chunk, read_pause_s)


def _head(method: str, path: str, token: str, headers: dict[str, str]) -> bytes:
    lines = [f"{method} {path} HTTP/1.1", "Host: 127.0.0.1", f"Authorization: Bearer {token}"]
    lines += [f"{k}: {v}" for k, v in headers.items()]
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


def _pieces(data: bytes, size: int) -> Iterator[bytes]:
    for i in range(0, len(data), size):
        yield data[i : i + size]


def _chunked(data: bytes, size: int) -> Iterator[bytes]:
    for piece in _pieces(data, size):
        yield f"{len(piece):x}\r\n".encode() + piece + b"\r\n"
    yield b"0\r\n\r\n"


# ------------------------------------------------------------------------------------ clients
class Load:
    """The clients' shared state: the server's address, tokens, fixture, deadline, recorder."""

    def __init__(self, url: str, tokens: list[str], fx: Fixture, args: argparse.Namespace) -> None:
        import httpx

        self.httpx = httpx
        self.url, self.tokens, self.fx, self.args = url, tokens, fx, args
        host, port = url.rsplit("/", 1)[-1].split(":")
        self.addr = (host, int(port))
        self.rec = Recorder()
        self._bad: dict[tuple[Any, int], list[Any]] = {}
        self.big_frame = b" " * int((REQUEST_MB + 1) * 1024 * 1024)
        self.deadline = time.monotonic() + args.seconds

    def client(self, i: int) -> Any:
        return self.httpx.Client(
            base_url=self.url,
            timeout=120,
            headers={"Authorization": f"Bearer {self.tokens[i]}"},
            transport=self.httpx.HTTPTransport(socket_options=NODELAY),
        )

    def timed(self, kind: str, fn: Callable[[], Any], expect: set[int]) -> Any:
        """Run one request ``fn`` (returns an httpx response or a status); record it."""
        t0 = time.perf_counter()
        try:
            r = fn()
        except Exception as err:  # a transport failure is a result too: record it
            self.rec.add(kind, f"error:{type(err).__name__}", time.perf_counter() - t0, False)
            return None
        status = r if isinstance(r, int) else r.status_code
        self.rec.add(kind, status, time.perf_counter() - t0, status in expect)
        return r

    def run_client(self, i: int) -> None:
        rng = random.Random(1000 + i)
        role = ROLES[i % len(ROLES)]
        if role not in self.args.roles:
            return  # the role is switched off (--roles): the client stays idle
        steps = {
            "check": self.check_round,
            "track": self.track_round,
            "bad": self.bad_round,
            "slow": self.slow_round,
        }[role]
        with self.client(i) as c:
            k = 0
            while time.monotonic() < self.deadline:
                steps(c, i, k, lambda: time.sleep(self.args.think_s * rng.uniform(0.5, 1.5)))
                k += 1

    # -- check
    def check_round(self, c: Any, i: int, k: int, think: Callable[[], None]) -> None:
        r = self.timed(
            "limits/check raw10k",
            lambda: c.post(
                "/v1/limits/check",
                content=self.fx.raw,
                headers={"content-type": "application/octet-stream", "x-shape": f"{self.fx.n},4"},
            ),
            {200},
        )
        if r is not None and r.status_code == 200:
            if not np.array_equal(np.asarray(orjson.loads(r.content)["inside"]), self.fx.inside):
                with self.rec.lock:
                    self.rec.check_mismatches += 1
        think()

    # -- track
    def track_round(self, c: Any, i: int, k: int, think: Callable[[], None]) -> None:
        fx = self.fx
        body = {"calibration": fx.calibration, "T_world_thorax": fx.T}
        r = self.timed("session create", lambda: c.post("/v1/sessions", json=body), {201, 429})
        if r is None or r.status_code != 201:
            time.sleep(min(float(r.headers.get("retry-after", 1)) if r is not None else 1, 2))
            return
        sid = r.json()["id"]
        diffs = []
        for (body_f, head_f, query_f), want in zip(fx.frames, fx.reference, strict=True):
            think()
            r = self.timed(
                "session frame (cloud)",
                lambda b=body_f, h=head_f, q=query_f: c.post(
                    f"/v1/sessions/{sid}/frames{q}",
                    content=b,
                    headers=h,
                ),
                {200},
            )
            if r is None or r.status_code != 200:
                break
            diffs.append(pose_difference(r.json()["pose"], want))
        head = _head(
            "POST",
            f"/v1/sessions/{sid}/frames",
            self.tokens[i],
            {"Content-Type": "application/json", "Transfer-Encoding": "chunked"},
        )
        self.timed(
            "oversized frame, chunked (own session)",
            lambda: raw_request(self.addr, head, _chunked(self.big_frame, 65536)),
            {413},
        )
        r = self.timed("session get", lambda: c.get(f"/v1/sessions/{sid}"), {200})
        if r is not None and r.status_code == 200 and r.json()["frames"] != len(diffs):
            with self.rec.lock:  # the oversized frame must have left the session alone
                self.rec.unexpected.append(f"session get: {r.json()['frames']} frames")
        other = self.tokens[(i + 1) % len(self.tokens)]
        self.timed(
            "session of another client",
            lambda: c.get(f"/v1/sessions/{sid}", headers={"Authorization": f"Bearer {other}"}),
            {404},
        )
        self.timed("session delete", lambda: c.delete(f"/v1/sessions/{sid}"), {200})
        if len(diffs) == len(fx.frames):
            with self.rec.lock:
                self.rec.sessions_compared += 1
                self.rec.frames_compared += len(diffs)
                self.rec.pose_diff = max(self.rec.pose_diff, *diffs)
        think()

    # -- bad
    def bad_requests(self, c: Any, i: int) -> list[tuple[str, Callable[[], Any], set[int]]]:
        octet = {"content-type": "application/octet-stream"}
        js = {"content-type": "application/json"}
        tok = self.tokens[i]
        big_check = b"\0" * int(LIMITS_MB * 1024 * 1024 * 1.5)
        big_session = b" " * int(1.2 * 1024 * 1024)
        big_frame = self.big_frame

        def oversized(path: str, data: bytes, headers: dict[str, str], chunked: bool) -> int:
            h = dict(headers)
            if chunked:
                h["Transfer-Encoding"] = "chunked"
                parts = _chunked(data, 65536)
            else:
                h["Content-Length"] = str(len(data))
                parts = _pieces(data, 65536)
            return raw_request(self.addr, _head("POST", path, tok, h), parts)

        shape = {**octet, "x-shape": f"{self.fx.n},4"}
        return [
            ("malformed: broken JSON", lambda: c.post("/v1/limits/check", content=b'{"quaternions": [[1, 0', headers=js), {400}),
            ("malformed: NaN quaternion", lambda: c.post("/v1/limits/check", content=b'{"quaternions": [[NaN, 0, 0, 1]]}', headers=js), {422}),
            ("malformed: non-unit quaternion", lambda: c.post("/v1/limits/check", json={"quaternions": [[2, 0, 0, 0]]}), {422}),
            ("malformed: wrong X-Shape", lambda: c.post("/v1/limits/check", content=self.fx.raw[:-4], headers=shape), {400, 422}),
            ("malformed: content type", lambda: c.post("/v1/limits/check", content=b"1 0 0 0", headers={"content-type": "text/plain"}), {415}),
            ("malformed: not UTF-8", lambda: c.post("/v1/limits/check", content=b'{"quaternions": "\xff\xfe"}', headers=js), {400}),
            ("malformed: bad calibration", lambda: c.post("/v1/sessions", json={"calibration": "%YAML:1.0\nfoo: [", "T_world_thorax": self.fx.T}), {422}),
            ("malformed: session body a list", lambda: c.post("/v1/sessions", content=b"[1, 2]", headers=js), {422}),
            ("malformed: unknown session", lambda: c.post("/v1/sessions/nope/frames", json={"points": [[0, 0, 0]], "frame": 0}), {404}),
            ("malformed: no token", lambda: c.post("/v1/limits/check", json={"quaternions": [[1, 0, 0, 0]]}, headers={"Authorization": ""}), {401}),
            ("malformed: wrong token", lambda: c.get("/v1/sessions/x", headers={"Authorization": "Bearer " + "x" * 24}), {401}),
            ("oversized: check, Content-Length", lambda: oversized("/v1/limits/check", big_check, shape, False), {413}),
            ("oversized: check, chunked", lambda: oversized("/v1/limits/check", big_check, shape, True), {413}),
            ("oversized: session, Content-Length", lambda: oversized("/v1/sessions", big_session, js, False), {413}),
            ("oversized: frame, Content-Length", lambda: oversized("/v1/sessions/nope/frames", big_frame, js, False), {413}),
        ]  # fmt: skip

    def bad_round(self, c: Any, i: int, k: int, think: Callable[[], None]) -> None:
        if (c, i) not in self._bad:  # built once per client: the oversized bodies are MBs
            self._bad[(c, i)] = self.bad_requests(c, i)
        reqs = self._bad[(c, i)]
        kind, fn, expect = reqs[k % len(reqs)]
        self.timed(kind, fn, expect)
        think()

    # -- slow
    def slow_round(self, c: Any, i: int, k: int, think: Callable[[], None]) -> None:
        tok = self.tokens[i]
        if k % 2 == 0:  # a small JSON body, 4 bytes every 0.1 s
            body = json.dumps({"quaternions": [[1.0, 0.0, 0.0, 0.0]] * 2}).encode()
            head = _head(
                "POST",
                "/v1/limits/check",
                tok,
                {"Content-Type": "application/json", "Content-Length": str(len(body))},
            )
            self.timed(
                "slow send (body dripped)",
                lambda: raw_request(self.addr, head, _pieces(body, 4), pause_s=0.1),
                {200},
            )
        else:  # a big answer read 4 kB every 5 ms
            head = _head(
                "POST",
                "/v1/limits/check?distance=true&field=true",
                tok,
                {
                    "Content-Type": "application/octet-stream",
                    "X-Shape": f"{self.fx.n},4",
                    "Content-Length": str(len(self.fx.raw)),
                },
            )
            self.timed(
                "slow read (answer trickled)",
                lambda: raw_request(
                    self.addr,
                    head,
                    _pieces(self.fx.raw, 65536),
                    read_chunk=4096,
                    read_pause_s=0.005,
                ),
                {200},
            )
        think()


# ------------------------------------------------------------------------------------- server
def client_process(
    url: str,
    tokens: list[str],
    fx: Fixture,
    args: argparse.Namespace,
    indices: list[int],
    ready: Any,
    go: Any,
    deadline: Any,
    out: Any,
) -> None:
    """One client process: threads for the clients ``indices``, started together with the
    other processes' (``go``) and stopped at the shared ``deadline`` (monotonic seconds); its
    recorder's tallies go to ``out``."""
    load = Load(url, tokens, fx, args)
    ready.put(os.getpid())
    go.wait()
    load.deadline = deadline.value
    threads = [threading.Thread(target=load.run_client, args=(i,)) for i in indices]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    out.put(load.rec.export())


@contextmanager
def client_processes(
    url: str, tokens: list[str], fx: Fixture, args: argparse.Namespace
) -> Iterator[Callable[[float], list[dict[str, Any]]]]:
    """``--client-processes`` processes (spawned) holding the clients ``i`` with ``i % P == p``,
    imported and connected before the clock starts. Yields ``start(seconds)``, which starts them
    and returns their tallies once they are done."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    P = args.client_processes
    ready, out, go, deadline = ctx.Queue(), ctx.Queue(), ctx.Event(), ctx.Value("d", 0.0)
    procs = [
        ctx.Process(
            target=client_process,
            args=(url, tokens, fx, args, list(range(p, args.clients, P)), ready, go, deadline, out),
            daemon=True,
        )
        for p in range(P)
    ]
    for pr in procs:
        pr.start()
    try:
        for _ in procs:
            ready.get(timeout=120)

        def start(seconds: float) -> list[dict[str, Any]]:
            deadline.value = time.monotonic() + seconds
            go.set()
            got = [out.get(timeout=seconds + 600) for _ in procs]
            for pr in procs:
                pr.join(timeout=30)
            return got

        yield start
    finally:
        for pr in procs:
            if pr.is_alive():
                pr.terminate()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def descendants(pid: int) -> list[int]:
    """Process ids of ``pid``'s children, grandchildren, ... (the server's fit workers and the
    forkserver that starts them), from ``/proc/PID/task/*/children``."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                kids = [int(k) for k in (task / "children").read_text().split()]
            except OSError:
                continue
            out += kids
            todo += kids
    return out


def workers_rss_mb(pid: int) -> float:
    """Resident memory of ``pid``'s descendants together, MiB (0 when none)."""
    total = 0.0
    for k in descendants(pid):
        try:
            total += rss_mb(k)
        except (OSError, RuntimeError):
            pass  # ended meanwhile
    return total


def rss_mb(pid: int) -> float:
    """Resident memory of process ``pid`` in MiB (``/proc/PID/status``, VmRSS)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"/proc/{pid}/status: no VmRSS line")


@contextmanager
def serve(
    mode: str, model_path: Path, tokens: list[str], log_path: Path
) -> Iterator[tuple[str, int]]:
    """A server on a free loopback port: ``(url, pid)``; always stopped at the end."""
    import httpx

    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    names = {t: f"client-{j:02d}" for j, t in enumerate(tokens)}
    if mode == "thread":
        import uvicorn

        from armtrack.tracker.service import create_app
        from armtrack.tracker.stages import track_config

        app = create_app(
            {"load": model_path},
            track_config(None),
            int(REQUEST_MB * 1024 * 1024),
            threads=1,
            tokens=names,
            max_limits_bytes=int(LIMITS_MB * 1024 * 1024),
        )
        server = uvicorn.Server(uvicorn.Config(app, port=port, log_level="warning"))
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        try:
            deadline = time.monotonic() + 60
            while not server.started:
                if not thread.is_alive() or time.monotonic() > deadline:
                    raise SystemExit("bench_service_load: the server thread did not start")
                time.sleep(0.02)
            yield url, os.getpid()
        finally:
            server.should_exit = True
            thread.join(30)
        return
    token_file = log_path.with_suffix(".tokens")
    token_file.write_text("".join(f"{n}:{t}\n" for t, n in names.items()), encoding="utf-8")
    cmd = [
        sys.executable, "-c", "from armtrack.cli import main; main()", "serve",
        "--port", str(port), "--limits", f"load={model_path}", "--threads", "1",
        "--token-file", str(token_file), "--max-limits-mb", str(LIMITS_MB),
        "--max-request-mb", str(REQUEST_MB), "--log-level", "warning",
    ]  # fmt: skip
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + 120
            while True:
                try:
                    httpx.get(url + "/healthz", timeout=2).raise_for_status()
                    break
                except httpx.TransportError:
                    if proc.poll() is not None or time.monotonic() > deadline:
                        raise SystemExit(f"bench_service_load: no server; see {log_path}") from None
                    time.sleep(0.1)
            yield url, proc.pid
        finally:
            token_file.unlink(missing_ok=True)
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(60)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(5)


def server_side_check_latency(log_path: Path, clients: int) -> dict[str, Any] | None:
    """p50/p95/p99 (ms) of the check clients' 200 answers to ``/v1/limits/check`` as the
    server's JSON access log timed them (headers in → answer written; ``--server subprocess``):
    the server's share of the latency the clients measure, without the clients' own wait for a
    core. ``None`` without such lines."""
    names = {f"token:client-{i:02d}" for i in range(clients) if ROLES[i % len(ROLES)] == "check"}
    ms = []
    for line in log_path.read_text(encoding="utf-8", errors="replace").splitlines():
        if not line.startswith("{"):
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if (
            rec.get("path") == "/v1/limits/check"
            and rec.get("status") == 200
            and rec.get("client") in names
        ):
            ms.append(float(rec["duration_ms"]))
    if not ms:
        return None
    a = np.asarray(ms)
    return {
        "count": int(a.size),
        **{f"p{p}_ms": round(float(np.percentile(a, p)), 2) for p in (50, 95, 99)},
    }


# --------------------------------------------------------------------------------------- main
def run(args: argparse.Namespace) -> dict[str, Any]:
    """Build the fixture, start the server, run the clients, sample RSS; the JSON document."""
    import secrets

    import torch
    from bench_service import model_path as default_model_path

    path = default_model_path(args.model)
    fx, _ = build_fixture(path, args.n, args.frames, args.cloud_body)
    rng = random.Random(0)
    tokens = [secrets.token_urlsafe(24) + f"{rng.random():.6f}"[2:] for _ in range(args.clients)]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    log_path = args.out.with_suffix(".server.log")
    with serve(args.server, path, tokens, log_path) as (url, pid):
        load = Load(url, tokens, fx, args)
        rss: list[tuple[float, float]] = []
        workers_rss: list[tuple[float, float]] = []  # the fit worker processes, together
        t0 = time.monotonic()
        done = threading.Event()

        def sample() -> None:
            while not done.is_set():
                rss.append((round(time.monotonic() - t0, 1), round(rss_mb(pid), 1)))
                if args.server == "subprocess":
                    workers_rss.append((rss[-1][0], round(workers_rss_mb(pid), 1)))
                done.wait(args.rss_every)

        sampler = threading.Thread(target=sample, daemon=True)
        if args.client_processes > 1:
            with client_processes(url, tokens, fx, args) as start:
                t0 = time.monotonic()
                sampler.start()
                for d in start(args.seconds):
                    load.rec.merge(d)
        else:
            threads = [
                threading.Thread(target=load.run_client, args=(i,)) for i in range(args.clients)
            ]
            load.deadline = t0 + args.seconds
            sampler.start()
            for t in threads:
                t.start()
            for t in threads:
                t.join()
        elapsed = time.monotonic() - t0
        rss.append((round(elapsed, 1), round(rss_mb(pid), 1)))
        if args.server == "subprocess":
            workers_rss.append((rss[-1][0], round(workers_rss_mb(pid), 1)))
        done.set()
        sampler.join()
    kinds = load.rec.summary()
    n5xx = sum(
        n for k in kinds.values() for s, n in k["status"].items() if s.isdigit() and s[0] == "5"
    )
    settle = min(60.0, elapsed / 3)  # memory is allowed to grow while caches warm up
    after = [m for t, m in rss if t >= settle] or [rss[-1][1]]
    check = kinds.get("limits/check raw10k", {})
    rec = load.rec
    return {
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "torch": torch.__version__,
            "cpus": os.cpu_count(),
            "affinity": len(os.sched_getaffinity(0)),
        },
        "args": {k: str(v) for k, v in vars(args).items()},
        "model": str(path),
        "server": {"mode": args.server, "url": url},
        "elapsed_s": round(elapsed, 1),
        "roles": {
            r: sum(ROLES[i % len(ROLES)] == r for i in range(args.clients))
            for r in sorted(set(args.roles))
        },
        "requests": sum(k["count"] for k in kinds.values()),
        "kinds": kinds,
        "check_server_side": (
            server_side_check_latency(log_path, args.clients)
            if args.server == "subprocess"
            else None
        ),
        "responses_5xx": n5xx,
        "unexpected": rec.unexpected,
        "check_mismatches": rec.check_mismatches,
        "rss_mb": rss,
        "workers_rss_mb": workers_rss,
        "rss": {
            "start_mb": rss[0][1],
            "settled_at_s": round(settle, 1),
            "settled_mb": after[0],
            "end_mb": rss[-1][1],
            "max_mb": max(m for _, m in rss),
            "growth_after_settling_mb": round(max(after) - after[0], 1),
        },
        "poses": {
            "sessions_compared": rec.sessions_compared,
            "frames_compared": rec.frames_compared,
            "max_abs_difference": rec.pose_diff,
            "identical": rec.pose_diff == 0.0 and rec.sessions_compared > 0,
        },
        "targets": {
            "no_5xx": n5xx == 0,
            "check_p99_le_50ms": bool(check) and check["p99_ms"] <= 50.0,
            "poses_identical": rec.pose_diff == 0.0 and rec.sessions_compared > 0,
        },
    }


def print_table(doc: dict[str, Any]) -> None:
    a = doc["args"]
    print(
        f"service load: {a['clients']} clients {doc['roles']}, {doc['elapsed_s']} s, think "
        f"{a['think_s']} s, server {doc['server']['mode']} ({doc['machine']['affinity']} CPUs), "
        f"clients in {a.get('client_processes', '1')} processes"
    )
    print(
        f"| {'request kind':<38} | {'count':>6} | {'p50 ms':>7} | {'p95 ms':>7} | {'p99 ms':>7} | statuses"
    )
    print(f"|{'-' * 40}|{'-' * 8}|{'-' * 9}|{'-' * 9}|{'-' * 9}|{'-' * 20}")
    for kind, k in doc["kinds"].items():
        st = ", ".join(f"{s}: {n}" for s, n in k["status"].items())
        print(
            f"| {kind:<38} | {k['count']:>6} | {k['p50_ms']:>7.1f} | {k['p95_ms']:>7.1f} "
            f"| {k['p99_ms']:>7.1f} | {st}"
        )
    srv = doc.get("check_server_side")
    if srv:
        print(
            f"limits/check as the server's access log times it (headers in → answer written): "
            f"p50 {srv['p50_ms']:.1f}, p95 {srv['p95_ms']:.1f}, p99 {srv['p99_ms']:.1f} ms "
            f"({srv['count']} answers)"
        )
    r, p = doc["rss"], doc["poses"]
    print(
        f"requests {doc['requests']}, 5xx {doc['responses_5xx']}, unexpected statuses "
        f"{len(doc['unexpected'])}, check answers differing from in-process "
        f"{doc['check_mismatches']}"
    )
    print(
        f"server RSS MiB: start {r['start_mb']}, at {r['settled_at_s']} s {r['settled_mb']}, end "
        f"{r['end_mb']}, max {r['max_mb']}; growth after {r['settled_at_s']} s "
        f"{r['growth_after_settling_mb']} MiB"
    )
    print("RSS over time (s: MiB): " + ", ".join(f"{t:g}: {m:g}" for t, m in doc["rss_mb"]))
    if doc.get("workers_rss_mb"):
        print(
            "fit workers' RSS together (s: MiB): "
            + ", ".join(f"{t:g}: {m:g}" for t, m in doc["workers_rss_mb"])
        )
    print(
        f"poses: {p['sessions_compared']} sessions, {p['frames_compared']} frames compared with "
        f"in-process tracking, max |difference| {p['max_abs_difference']:.3g} "
        f"({'identical' if p['identical'] else 'NOT identical'})"
    )
    print(f"targets: {doc['targets']}")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--seconds", type=float, default=180.0, help="duration of the load")
    ap.add_argument("--clients", type=int, default=32, help="concurrent client threads")
    ap.add_argument(
        "--client-processes",
        type=int,
        default=4,
        help="processes the client threads are spread over (1: all in this process)",
    )
    ap.add_argument("--think-s", type=float, default=0.1, help="mean pause between requests")
    ap.add_argument("--n", type=int, default=10_000, help="quaternions per check")
    ap.add_argument("--frames", type=int, default=6, help="frames per tracking session")
    ap.add_argument("--rss-every", type=float, default=5.0, help="RSS sampling period, s")
    ap.add_argument("--server", choices=("subprocess", "thread"), default="subprocess")
    ap.add_argument(
        "--roles",
        default=",".join(sorted(set(ROLES))),
        help="comma-separated roles that run (the others' clients stay idle), e.g. check",
    )
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument(
        "--cloud-body",
        choices=("raw", "json"),
        default="raw",
        help="frames as raw float32 clouds (application/octet-stream) or JSON",
    )
    ap.add_argument("--out", type=Path, default=REPO / "results" / "bench_service_load.json")
    args = ap.parse_args(argv)
    args.roles = tuple(r.strip() for r in args.roles.split(",") if r.strip())
    if not args.roles or set(args.roles) - set(ROLES):
        ap.error(f"--roles: expected a comma-separated subset of {sorted(set(ROLES))}")
    if args.clients < 1 or args.seconds <= 0 or args.frames < 1 or args.n < 1:
        ap.error("--clients, --seconds, --frames and --n must be positive")
    if not 1 <= args.client_processes <= args.clients:
        ap.error("--client-processes: expected 1 to --clients")
    return args


def load_test(args: argparse.Namespace) -> dict[str, Any]:
    """:func:`run`, its JSON written to ``args.out`` and its table printed."""
    doc = run(args)
    write_json(args.out, doc)
    print_table(doc)
    print(f"wrote {args.out}")
    return doc


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from armtrack.threads import set_threads

    args = parse_args(argv)
    set_threads(1, opencv=True)  # this process's share of the cores: the clients and baselines
    return load_test(args)


if __name__ == "__main__":
    main()
