"""The tracking service over real HTTP: limit queries, tracking sessions, every bad request.

A uvicorn server runs the app of :func:`armtrack.tracker.service.create_app` in a background thread on a
free loopback port for the whole module (so a test can also patch the fit to raise); the clients
are httpx. Answers are compared with the same computations done in-process. After every bad
request the server must still answer. One test starts ``armtrack serve`` as a subprocess.
"""

from __future__ import annotations

import base64
import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
import torch
import uvicorn
import yaml

from armtrack.config import load_config
from armtrack.limits.rotations import quaternion_to_matrix, random_quaternion
from armtrack.limits.synth import compose_swing_twist
from armtrack.tracker.fitting.body import ArmBody
from armtrack.tracker.fitting.sequence import SequenceTracker, TrackConfig, synthetic_arm_cloud

from .test_fit import T_SCENE, limits_model_path, model_cache_dir

REPO = Path(__file__).resolve().parents[2]
SCENE = REPO / "sample_scenes" / "inverted_arm"
MAX_BYTES = 4 * 1024 * 1024
NODELAY = [(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)]


# ------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def model_path(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return limits_model_path(model_cache_dir(request, tmp_path_factory))


@pytest.fixture(scope="module")
def model(model_path: Path):  # type: ignore[no-untyped-def]
    from armtrack.limits.model import JointLimitModel

    return JointLimitModel.load(model_path, side="right")


def _free_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    return sock


@contextmanager
def serving(app, timeout_graceful_shutdown: float | None = None) -> Iterator[tuple[str, object]]:  # type: ignore[no-untyped-def]
    sock = _free_socket()
    port = sock.getsockname()[1]
    server = uvicorn.Server(
        uvicorn.Config(
            app,
            log_level="warning",
            lifespan="on",
            timeout_graceful_shutdown=timeout_graceful_shutdown,
        )
    )
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 30
        while not server.started:
            if not thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the test server did not start")
            time.sleep(0.01)
        yield f"http://127.0.0.1:{port}", server
    finally:
        server.should_exit = True
        thread.join(15)
        sock.close()
    assert not thread.is_alive(), "the test server did not stop"


@pytest.fixture(scope="module")
def base_url(model) -> Iterator[str]:  # type: ignore[no-untyped-def]
    """A live server: models 'quick' (the default) and 'copy' (the same model), 4 MiB limit."""
    from armtrack.tracker.service import create_app

    app = create_app(  # fitted in threads: tests patch the fit (worker processes: test_service_workers)
        {"quick": model, "copy": model}, max_request_bytes=MAX_BYTES, fit_workers=2, fit_processes=0
    )
    with serving(app) as (url, _):
        yield url


@pytest.fixture
def client(base_url: str) -> Iterator[httpx.Client]:
    with httpx.Client(
        base_url=base_url, timeout=60, transport=httpx.HTTPTransport(socket_options=NODELAY)
    ) as c:
        yield c
        assert c.get("/healthz").status_code == 200, "the server stopped answering"


def _detail(r: httpx.Response) -> str:
    body = r.json()
    assert set(body) == {"detail"} and isinstance(body["detail"], str), body
    return body["detail"]


def _quats(n: int, seed: int = 0) -> np.ndarray:
    g = torch.Generator().manual_seed(seed)
    return random_quaternion(n, generator=g, dtype=torch.float64).numpy()


# -------------------------------------------------------------------------------- service
def test_healthz_and_openapi(client: httpx.Client) -> None:
    h = client.get("/healthz").json()
    assert h["status"] == "ok" and h["default_model"] == "quick"
    assert list(h["models"]) == ["quick", "copy"] and h["models"]["quick"]["side"] == "right"
    assert h["max_request_bytes"] == MAX_BYTES and isinstance(h["sessions"], int)
    assert h["version"] and h["fit_workers"] == 2
    doc = client.get("/openapi.json").json()
    for path in (
        "/healthz",
        "/v1/limits/check",
        "/v1/limits/project",
        "/v1/sessions",
        "/v1/sessions/{session_id}",
        "/v1/sessions/{session_id}/frames",
    ):
        assert path in doc["paths"], path
    schemas = doc["components"]["schemas"]
    check = doc["paths"]["/v1/limits/check"]["post"]["requestBody"]["content"]
    assert set(check) == {"application/json", "application/octet-stream"}
    assert "quaternions" in schemas["CheckRequest"]["properties"]
    props = schemas["SessionCreate"]["properties"]
    assert {"T_world_thorax", "tracker", "sizes"} <= set(props)  # the torso pose: arm only
    frames = doc["paths"]["/v1/sessions/{session_id}/frames"]["post"]["requestBody"]["content"]
    assert "multipart/form-data" in frames and "points" in schemas["FramePointsRequest"]["required"]
    # the frame number is required, and the schema says why (issue 16, item 8)
    for k in ("FramePointsRequest", "FrameImagesRequest"):
        assert "frame" in schemas[k]["required"], k
        assert "any order" in schemas[k]["properties"]["frame"]["description"]
    assert "swagger" in client.get("/docs").text.lower()
    refs = _refs(doc)
    assert refs and all(r.startswith("#/components/schemas/") for r in refs)
    missing = sorted(r for r in refs if r.rsplit("/", 1)[1] not in schemas)
    assert not missing, f"dangling $refs in /openapi.json: {missing}"


def _refs(node: object) -> set[str]:
    if isinstance(node, dict):
        out = {node["$ref"]} if isinstance(node.get("$ref"), str) else set()
        return out.union(*(_refs(v) for v in node.values()))
    if isinstance(node, list):
        return set().union(*(_refs(v) for v in node))
    return set()


# ---------------------------------------------------------------------------------- limits
def test_check_matches_in_process_for_both_signs(client: httpx.Client, model) -> None:  # type: ignore[no-untyped-def]
    q = _quats(3000)
    r = client.post("/v1/limits/check", json={"quaternions": q.tolist(), "distance": True})
    assert r.status_code == 200, r.text
    out = r.json()
    t = torch.from_numpy(q)
    inside = model.contains(t).numpy()
    assert out["model"] == "quick" and out["n"] == 3000 and "field" not in out
    assert 0 < inside.sum() < 3000
    assert np.array_equal(out["inside"], inside)
    np.testing.assert_allclose(out["distance_deg"], model.distance_deg(t).numpy(), atol=1e-9)
    assert (np.asarray(out["distance_deg"])[inside] >= 0).all()
    neg = client.post("/v1/limits/check?field=true", json={"quaternions": (-q).tolist()}).json()
    assert neg["inside"] == out["inside"], "q and -q are the same rotation"
    np.testing.assert_allclose(neg["field"], model.field(t).numpy(), rtol=1e-9)


def test_check_accepts_raw_float32_and_rounded_json(client: httpx.Client, model) -> None:  # type: ignore[no-untyped-def]
    q = _quats(10_000, seed=1)
    q32 = q.astype("<f4")
    r = client.post(
        "/v1/limits/check",
        content=q32.tobytes(),
        headers={"content-type": "application/octet-stream", "x-shape": "10000,4"},
    )
    assert r.status_code == 200, r.text
    q64 = q32.astype(np.float64)
    q64 /= np.linalg.norm(q64, axis=1, keepdims=True)
    assert np.array_equal(r.json()["inside"], model.contains(torch.from_numpy(q64)).numpy())
    # 6 decimals: norms off by ~1e-6, within the tolerance, normalised by the server
    rounded = client.post("/v1/limits/check", json={"quaternions": q.round(6).tolist()}).json()
    agree = np.mean(np.asarray(rounded["inside"]) == model.contains(torch.from_numpy(q)).numpy())
    assert agree > 0.999


def test_small_checks_run_on_the_event_loop_and_large_ones_in_a_thread(
    client: httpx.Client, model, monkeypatch: pytest.MonkeyPatch
) -> None:  # type: ignore[no-untyped-def]
    """Checks of at most ``inline_check_max`` (16384) orientations without distances are
    answered on the event loop; bigger ones, and distances, in a thread. Same answers."""
    import armtrack.tracker.service.app as app_module

    threaded: list[str] = []
    real = app_module.run_in_threadpool

    async def counting(fn, *args, **kwargs):  # type: ignore[no-untyped-def]
        threaded.append(getattr(fn, "__name__", "?"))
        return await real(fn, *args, **kwargs)

    monkeypatch.setattr(app_module, "run_in_threadpool", counting)
    raw = {"content-type": "application/octet-stream"}
    for n, flags, in_thread in (
        (16384, "", False),
        (16384, "?field=true", False),
        (16385, "", True),
        (100, "?distance=true", True),
    ):
        q = _quats(n, seed=n).astype("<f4")
        threaded.clear()
        r = client.post(
            "/v1/limits/check" + flags, content=q.tobytes(), headers={**raw, "x-shape": f"{n},4"}
        )
        assert r.status_code == 200, r.text
        assert threaded == (["compute"] if in_thread else []), (n, flags, threaded)
        q64 = q.astype(np.float64)
        q64 /= np.linalg.norm(q64, axis=1, keepdims=True)
        assert np.array_equal(r.json()["inside"], model.contains(torch.from_numpy(q64)).numpy())
    with pytest.raises(ValueError, match="inline_check_max"):
        app_module.create_app({"quick": model}, inline_check_max=-1, fit_processes=0)


def test_check_with_matrices_and_a_named_model(client: httpx.Client, model) -> None:  # type: ignore[no-untyped-def]
    q = _quats(500, seed=2)
    R = quaternion_to_matrix(torch.from_numpy(q)).numpy()
    r = client.post("/v1/limits/check", json={"matrices": R.tolist(), "model": "copy"})
    assert r.status_code == 200, r.text
    assert r.json()["model"] == "copy"
    assert np.array_equal(r.json()["inside"], model.contains(torch.from_numpy(q)).numpy())
    raw = client.post(
        "/v1/limits/check?model=copy",
        content=R.astype("<f8").tobytes(),
        headers={
            "content-type": "application/octet-stream",
            "x-shape": "500,3,3",
            "x-dtype": "float64",
        },
    )
    assert raw.json()["inside"] == r.json()["inside"]


def test_project_round_trip(client: httpx.Client, model) -> None:  # type: ignore[no-untyped-def]
    q = _quats(400, seed=3)
    r = client.post("/v1/limits/project", json={"quaternions": q.tolist()})
    assert r.status_code == 200, r.text
    out = r.json()
    p = np.asarray(out["quaternions"])
    was = np.asarray(out["was_inside"])
    moved = np.asarray(out["moved_deg"])
    assert p.shape == (400, 4) and 0 < was.sum() < 400
    assert bool(model.contains(torch.from_numpy(p)).all()), "projections land inside"
    np.testing.assert_allclose(p[was], q[was], atol=1e-12)  # valid ones unchanged
    assert np.all(moved[was] < 1e-6) and np.all(moved[~was] > 0)
    np.testing.assert_allclose(p, model.project(torch.from_numpy(q)).numpy(), atol=1e-9)
    assert np.all(np.sum(p * q, axis=1) >= 0), "results stay on the input's hemisphere"
    R = quaternion_to_matrix(torch.from_numpy(q[:20])).numpy()
    m = client.post("/v1/limits/project", json={"matrices": R.tolist(), "margin_deg": 5}).json()
    Rp = np.asarray(m["matrices"])
    assert Rp.shape == (20, 3, 3)
    np.testing.assert_allclose(
        Rp,
        quaternion_to_matrix(torch.tensor(m["quaternions"], dtype=torch.float64)).numpy(),
        atol=1e-12,
    )
    deeper = model.distance_deg(torch.tensor(m["quaternions"], dtype=torch.float64)).numpy()
    assert np.all(deeper[~np.asarray(m["was_inside"])] > 0)


def test_empty_batches(client: httpx.Client) -> None:
    r = client.post("/v1/limits/check", json={"quaternions": [], "distance": True})
    assert r.status_code == 200 and r.json()["inside"] == [] and r.json()["distance_deg"] == []
    r = client.post("/v1/limits/project", json={"matrices": []})
    assert r.status_code == 200, r.text
    assert r.json()["quaternions"] == [] and r.json()["matrices"] == []


_Q1 = [[1.0, 0.0, 0.0, 0.0]]
BAD_LIMIT_REQUESTS = [
    ("nan", {"json": {"quaternions": [[1.0, 0.0, 0.0, float("nan")]]}}, 422, "NaN"),
    ("non-unit", {"json": {"quaternions": [[1.0, 0.0, 0.0, 0.0], [2.0, 0, 0, 0]]}}, 422, "row 1"),
    ("shape", {"json": {"quaternions": [[1.0, 0.0, 0.0]]}}, 422, "expected shape (N, 4)"),
    (
        "raw shape",
        {"content": b"\0" * 24, "ct": "application/octet-stream", "shape": "2,3"},
        422,
        "(N, 4) (w, x, y, z) or rotation matrices (N, 3, 3)",
    ),
    ("ragged", {"json": {"quaternions": [[1.0, 0, 0, 0], [1.0]]}}, 422, "ragged"),
    ("strings", {"json": {"quaternions": [["a", "b", "c", "d"]]}}, 422, "non-numbers"),
    ("matrix", {"json": {"matrices": [[[2.0, 0, 0], [0, 1, 0], [0, 0, 1]]]}}, 422, "RᵀR"),
    ("reflection", {"json": {"matrices": [[[-1.0, 0, 0], [0, 1, 0], [0, 0, 1]]]}}, 422, "det"),
    ("both", {"json": {"quaternions": _Q1, "matrices": [np.eye(3).tolist()]}}, 422, "exactly one"),
    ("neither", {"json": {"model": "quick"}}, 422, "exactly one"),
    ("unknown key", {"json": {"quaternions": _Q1, "quaternion": 1}}, 422, "unknown keys"),
    ("model", {"json": {"quaternions": _Q1, "model": "nope"}}, 404, "'quick'"),
    (
        "malformed",
        {"content": b'{"quaternions": [[1, 0, 0, 0]', "ct": "application/json"},
        400,
        "malformed JSON",
    ),
    ("empty", {"content": b"", "ct": "application/json"}, 400, "empty"),
    ("not object", {"json": [[1.0, 0, 0, 0]]}, 422, "JSON object"),
    ("type", {"content": b"1,0,0,0", "ct": "text/csv"}, 415, "text/csv"),
    ("no shape", {"content": b"\0" * 16, "ct": "application/octet-stream"}, 400, "X-Shape"),
    (
        "bytes",
        {"content": b"\0" * 12, "ct": "application/octet-stream", "shape": "1,4"},
        422,
        "needs 16 bytes",
    ),
]


@pytest.mark.parametrize("path", ["/v1/limits/check", "/v1/limits/project"])
@pytest.mark.parametrize(
    ("case", "kw", "status", "needle"), BAD_LIMIT_REQUESTS, ids=[c[0] for c in BAD_LIMIT_REQUESTS]
)
def test_bad_limit_requests_get_a_clear_4xx(
    client: httpx.Client, path: str, case: str, kw: dict, status: int, needle: str
) -> None:
    headers = {}
    if "ct" in kw:
        headers["content-type"] = kw["ct"]
    if "shape" in kw:
        headers["x-shape"] = kw["shape"]
    if "json" in kw:
        content = json.dumps(kw["json"]).encode()
        headers["content-type"] = "application/json"
    else:
        content = kw["content"]
    r = client.post(path, content=content, headers=headers)
    assert r.status_code == status, (case, r.text)
    assert needle in _detail(r), (case, r.text)


def test_check_flags_and_project_margin_are_validated(client: httpx.Client) -> None:
    r = client.post("/v1/limits/check", json={"quaternions": _Q1, "distance": "yes"})
    assert r.status_code == 422 and "true or false" in _detail(r)
    r = client.post("/v1/limits/project", json={"quaternions": _Q1, "distance": True})
    assert r.status_code == 422 and "unknown keys ['distance']" in _detail(r)
    r = client.post("/v1/limits/project", json={"quaternions": _Q1, "margin_deg": 90})
    assert r.status_code == 422 and "margin_deg" in _detail(r)
    r = client.post("/v1/limits/project?margin_deg=-1", json={"quaternions": _Q1})
    assert r.status_code == 422 and "margin_deg" in _detail(r)


def test_request_size_limit(client: httpx.Client) -> None:
    big = b"[" + b" " * (MAX_BYTES + 10) + b"]"
    r = client.post("/v1/limits/check", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and "Content-Length" in _detail(r)

    def chunks() -> Iterator[bytes]:  # no Content-Length: chunked transfer encoding
        for _ in range(6):
            yield b" " * (MAX_BYTES // 4)

    r = client.post(
        "/v1/limits/check", content=chunks(), headers={"content-type": "application/json"}
    )
    assert r.status_code == 413 and "streamed" in _detail(r)
    small = json.dumps({"quaternions": _quats(50).tolist()}).encode()
    ok = client.post("/v1/limits/check", content=chunks_of(small))
    assert ok.status_code == 200 and len(ok.json()["inside"]) == 50


def chunks_of(data: bytes) -> Iterator[bytes]:
    for i in range(0, len(data), 7):
        yield data[i : i + 7]


# -------------------------------------------------------------------------------- sessions
def _arm_sequence(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Shoulder quaternions (n, 4) and flexions (n,) deg of a slow, valid arm motion."""
    q = compose_swing_twist(
        torch.linspace(70.0, 80.0, n, dtype=torch.float64),
        torch.full((n,), 45.0, dtype=torch.float64),
        torch.linspace(-30.0, -20.0, n, dtype=torch.float64),
    ).numpy()
    return q, np.linspace(80.0, 70.0, n)


def _clouds(n: int, seed: int = 0) -> list[np.ndarray]:
    q, flex = _arm_sequence(n)
    return [
        synthetic_arm_cloud(q[i], flex[i], ArmBody(), T_SCENE, n_points=900, seed=seed + i)
        for i in range(n)
    ]


def _in_process(model, cfg_dict: dict, clouds: list[np.ndarray], init=None) -> list[dict]:  # type: ignore[no-untyped-def]
    from armtrack.fileio import json_safe

    cfg = load_config(TrackConfig, cfg_dict)
    tr = SequenceTracker(ArmBody(), cfg.fit, model, truth_init=init)
    return [json_safe(tr.step(i, c, T_SCENE).to_dict()) for i, c in enumerate(clouds)]


def _same_pose(a: dict, b: dict) -> None:
    for k in ("shoulder_quaternion_wxyz", "elbow_mm", "wrist_mm"):
        np.testing.assert_allclose(a[k], b[k], atol=1e-6, err_msg=k)
    assert (a["frame"], a["status"], a["init"], a["iterations"]) == (
        b["frame"],
        b["status"],
        b["init"],
        b["iterations"],
    )


def _new_session(client: httpx.Client, **extra: object) -> dict:
    body = {"T_world_thorax": T_SCENE.tolist(), **extra}
    r = client.post("/v1/sessions", json=body)
    assert r.status_code == 201, r.text
    return r.json()


def test_session_of_point_clouds_warm_starts(client: httpx.Client, model) -> None:  # type: ignore[no-untyped-def]
    clouds = _clouds(3)
    s = _new_session(client, config=["fit.max_iter=10"])
    assert s["limits"] == "quick" and s["prior"] == "both" and s["cameras"] == []
    assert s["config"]["fit"]["max_iter"] == 10
    poses = []
    for i, c in enumerate(clouds):
        r = client.post(f"/v1/sessions/{s['id']}/frames", json={"points": c.tolist(), "frame": i})
        assert r.status_code == 200, r.text
        assert r.json()["cloud_points"] == len(c)
        poses.append(r.json()["pose"])
    assert [p["frame"] for p in poses] == [0, 1, 2]
    assert [p["init"] for p in poses] == ["search", "warm", "warm"]
    assert all(p["status"] in ("converged", "max_iter") for p in poses)
    for got, want in zip(poses, _in_process(model, s["config"], clouds), strict=True):
        _same_pose(got, want)
    info = client.get(f"/v1/sessions/{s['id']}").json()
    assert info["frames"] == 3 and info["last_frame"] == 2 and info["last_pose"] == poses[-1]
    assert not info["busy"]
    # an explicit frame index after the last is fine; one that does not follow it is refused
    r = client.post(f"/v1/sessions/{s['id']}/frames", json={"points": [], "frame": 7})
    assert r.status_code == 200 and r.json()["pose"]["status"] == "no_data"
    assert r.json()["pose"]["init"] == "carry"
    r = client.post(f"/v1/sessions/{s['id']}/frames", json={"points": [], "frame": 7})
    assert r.status_code == 409 and "increasing" in _detail(r)
    n_before = client.get("/healthz").json()["sessions"]
    d = client.delete(f"/v1/sessions/{s['id']}")
    assert d.status_code == 200 and d.json() == {"deleted": s["id"], "frames": 4}
    assert client.get(f"/v1/sessions/{s['id']}").status_code == 404
    assert client.get("/healthz").json()["sessions"] == n_before - 1


def test_session_without_limits_and_initial_pose(client: httpx.Client, model) -> None:  # type: ignore[no-untyped-def]
    q, flex = _arm_sequence(2)
    clouds = _clouds(2, seed=5)
    s = _new_session(
        client,
        limits=None,
        initial_pose={"shoulder_quaternion_wxyz": q[0].tolist(), "elbow_flexion_deg": flex[0]},
    )
    assert s["limits"] is None and s["prior"] == "none"
    poses = [
        client.post(
            f"/v1/sessions/{s['id']}/frames", json={"points": c.tolist(), "frame": i}
        ).json()["pose"]
        for i, c in enumerate(clouds)
    ]
    assert [p["init"] for p in poses] == ["truth", "warm"]
    assert poses[0]["limit_field"] is None  # NaN without a model → null
    want = _in_process(None, s["config"], clouds, init=(q[0], flex[0]))
    for got, w in zip(poses, want, strict=True):
        _same_pose(got, w)
    client.delete(f"/v1/sessions/{s['id']}")


def _png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


@pytest.fixture(scope="module")
def scene():  # type: ignore[no-untyped-def]
    from armtrack.tracker.synthetic.scene_dir import SceneDir

    sd = SceneDir(SCENE)
    return sd, sd.rig(), sd.read_truth()


def _scene_session(client: httpx.Client, scene, frame: int = 0) -> dict:  # type: ignore[no-untyped-def]
    sd, _, truth = scene
    i = truth.index(frame)
    body = yaml.safe_load((REPO / "configs" / "body" / "default.yaml").read_text())
    r = client.post(
        "/v1/sessions",
        json={
            "calibration": sd.calibration_yaml.read_text(),
            "body": body,
            "T_world_thorax": truth.T_world_thorax[i].tolist(),
            "initial_pose": {
                "shoulder_quaternion_wxyz": truth.shoulder_q[i].tolist(),
                "elbow_flexion_deg": float(truth.elbow_flexion_deg[i]),
            },
        },
    )
    assert r.status_code == 201, r.text
    return r.json()


def test_session_of_image_frame_sets(client: httpx.Client, model, scene) -> None:  # type: ignore[no-untyped-def]
    from armtrack.tracker.sensing.pointcloud import frame_point_cloud

    sd, rig, truth = scene
    s = _scene_session(client, scene)
    cams = s["cameras"]
    assert cams == ["cam0", "cam1", "cam2", "cam3"]
    imgs = [sd.read_images(f, cams) for f in (0, 1)]
    files = {c: (f"{c}.png", _png(imgs[0][c]), "image/png") for c in cams}
    r0 = client.post(f"/v1/sessions/{s['id']}/frames", files=files, data={"frame": "0"})
    assert r0.status_code == 200, r0.text
    b64 = {c: base64.b64encode(_png(imgs[1][c])).decode() for c in cams}
    r1 = client.post(f"/v1/sessions/{s['id']}/frames", json={"images": b64, "frame": 1})
    assert r1.status_code == 200, r1.text
    got = [r0.json(), r1.json()]
    assert [g["pose"]["init"] for g in got] == ["truth", "warm"]
    assert got[0]["timings_s"]["stereo"] > 0 and got[0]["cloud_points"] > 500
    # the same two frames in-process
    cfg = load_config(TrackConfig, s["config"])
    tr = SequenceTracker(
        ArmBody(),
        cfg.fit,
        model,
        viewpoints_mm=np.stack([c.center_mm for c in rig.cameras]),
        truth_init=(truth.shoulder_q[0], float(truth.elbow_flexion_deg[0])),
    )
    for f, g in zip((0, 1), got, strict=True):
        pts = frame_point_cloud(imgs[f], rig, cfg.stereo).points
        assert g["cloud_points"] == len(pts)
        want = tr.step(f, pts, truth.T_world_thorax[truth.index(f)]).to_dict()
        _same_pose(g["pose"], want)
    true_elbow = truth.elbow_mm[truth.index(1)]
    assert np.linalg.norm(np.asarray(got[1]["pose"]["elbow_mm"]) - true_elbow) < 30.0
    client.delete(f"/v1/sessions/{s['id']}")


def test_bad_image_frame_sets_leave_the_session_alone(client: httpx.Client, scene) -> None:  # type: ignore[no-untyped-def]
    sd = scene[0]
    s = _scene_session(client, scene)
    url = f"/v1/sessions/{s['id']}/frames"
    imgs = sd.read_images(0, s["cameras"])
    good = {c: (f"{c}.png", _png(imgs[c]), "image/png") for c in s["cameras"]}
    small = cv2.resize(imgs["cam2"], (320, 240))
    cases = [
        ({k: v for k, v in good.items() if k != "cam3"}, "missing cameras ['cam3']"),
        ({**good, "cam9": good["cam0"]}, "unknown camera names ['cam9']"),
        ({**good, "cam2": ("cam2.png", _png(small), "image/png")}, "320x240"),
        ({**good, "cam1": ("cam1.png", b"not an image", "image/png")}, "not a decodable image"),
    ]
    for files, needle in cases:
        r = client.post(url, files=files, data={"frame": "0"})
        assert r.status_code == 422 and needle in _detail(r), r.text
    r = client.post(url, files=good, data={"frame": "x"})
    assert r.status_code == 422 and "frame" in _detail(r)
    r = client.post(url, json={"images": {c: "***" for c in s["cameras"]}, "frame": 0})
    assert r.status_code == 422 and "base64" in _detail(r)
    info = client.get(f"/v1/sessions/{s['id']}").json()
    assert info["frames"] == 0 and info["last_pose"] is None
    plain = _new_session(client)
    r = client.post(f"/v1/sessions/{plain['id']}/frames", files=good, data={"frame": "0"})
    assert r.status_code == 422 and "without a calibration" in _detail(r)
    for sid in (s["id"], plain["id"]):
        client.delete(f"/v1/sessions/{sid}")


BAD_SESSIONS = [
    ("model", {"limits": "nope"}, 404, "loaded models are ['copy', 'quick']"),
    ("override", {"config": ["fit.max_itr=3"]}, 422, "fit.max_itr"),
    ("value", {"config": ["fit.max_iter=0"]}, 422, "fit.max_iter"),
    ("kv", {"config": ["fit.max_iter"]}, 422, "KEY=VALUE"),
    ("prior", {"limits": None, "config": ["fit.prior=both"]}, 422, "needs a joint-limit model"),
    ("calibration", {"calibration": "names: [a]\n"}, 422, "calibration"),
    ("body", {"body": {"upper_arm": {"lenght_mm": 3}}}, 422, "body"),
    ("torso", {"T_world_thorax": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}, 422, "(4, 4)"),
    ("torso rot", {"T_world_thorax": (2 * np.eye(4)).tolist()}, 422, "rotation"),
    (
        "init",
        {"initial_pose": {"shoulder_quaternion_wxyz": [2, 0, 0, 0], "elbow_flexion_deg": 10}},
        422,
        "unit quaternion",
    ),
    ("truth", {"config": ["fit.init=truth"]}, 422, "truth_init"),
    ("key", {"calibraton": "x"}, 422, "unknown key 'calibraton'"),
]


def test_openapi_documents_raw_cloud_frames(client: httpx.Client) -> None:
    """Issue 17: a client reading /openapi.json finds the raw cloud format, and its example runs."""
    import re

    op = client.get("/openapi.json").json()["paths"]["/v1/sessions/{session_id}/frames"]["post"]
    text = op["description"]
    for needle in ("application/octet-stream", "X-Shape: N,3", "?frame=n", "X-T-World-Thorax"):
        assert needle in text, needle
    assert (
        "X-Shape"
        in op["requestBody"]["content"]["application/octet-stream"]["schema"]["description"]
    )
    params = {(p["in"], p["name"]) for p in op["parameters"]}
    assert {("path", "session_id"), ("query", "frame"), ("header", "X-Shape")} <= params
    assert {("header", "X-Dtype"), ("header", "X-T-World-Thorax")} <= params
    example = re.search(r"```python\n(.*?)```", text, re.S)
    assert example, "no Python example in the frame route's description"
    s = _new_session(client)
    scope = {
        "np": np,
        "httpx": client,  # the example's httpx.post, against the test server
        "json": json,
        "url": "",
        "session_id": s["id"],
        "cloud_mm": _clouds(1, seed=3)[0],
        "T_world_thorax": T_SCENE,
    }
    page = (REPO / "docs" / "service.md").read_text(encoding="utf-8")
    assert example.group(0) in page, "docs/service.md's Python example differs from OpenAPI's"
    exec(example.group(1), scope)
    r = scope["r"]
    assert r.status_code == 200 and r.json()["frame"] == 7, r.text
    client.delete(f"/v1/sessions/{s['id']}")


@pytest.mark.parametrize(
    ("case", "extra", "status", "needle"), BAD_SESSIONS, ids=[c[0] for c in BAD_SESSIONS]
)
def test_bad_session_requests(
    client: httpx.Client, case: str, extra: dict, status: int, needle: str
) -> None:
    n = client.get("/healthz").json()["sessions"]
    r = client.post("/v1/sessions", json={"T_world_thorax": T_SCENE.tolist(), **extra})
    assert r.status_code == status and needle in _detail(r), (case, r.text)
    assert client.get("/healthz").json()["sessions"] == n


def test_bad_frame_requests(client: httpx.Client) -> None:
    s = _new_session(client)
    url = f"/v1/sessions/{s['id']}/frames"
    cloud = _clouds(1)[0]
    cases = [
        ({"content": b'{"points": [[0.0, 1.0, NaN]]}'}, 422, "NaN"),
        ({"json": {"points": [[0.0, 1.0]]}}, 422, "(N, 3)"),
        ({"json": {"points": [], "images": {}}}, 422, "exactly one"),
        ({"json": {"points": [], "frame": -1}}, 422, "non-negative"),
        ({"json": {"points": [], "frame": 1.5}}, 422, "non-negative"),
        ({"json": {"points": [], "frame": 0, "T_world_thorax": [[1]]}}, 422, "T_world_thorax"),
        ({"json": {"points": cloud.tolist()}}, 422, "frame: required"),
        ({"json": {"points": [], "colour": 1}}, 422, "unknown keys"),
        ({"content": b"{points", "headers": {"content-type": "application/json"}}, 400, "JSON"),
        ({"content": b"x", "headers": {"content-type": "text/plain"}}, 415, "text/plain"),
    ]
    for kw, status, needle in cases:
        r = client.post(url, **kw)
        assert r.status_code == status and needle in _detail(r), (kw, r.text)
    r = client.post("/v1/sessions/nope/frames", json={"points": cloud.tolist(), "frame": 0})
    assert r.status_code == 404 and "'nope'" in _detail(r)
    assert client.delete("/v1/sessions/nope").status_code == 404
    assert client.get("/v1/sessions/nope").status_code == 404
    r = client.post(url, json={"points": cloud.tolist(), "frame": 0})
    assert r.status_code == 200 and r.json()["frame"] == 0, "bad requests changed nothing"
    client.delete(f"/v1/sessions/{s['id']}")


def test_two_sessions_at_once(client: httpx.Client, base_url: str, model) -> None:  # type: ignore[no-untyped-def]
    runs = {"a": _clouds(3, seed=10), "b": _clouds(3, seed=20)}
    ids = {k: _new_session(client, config=["fit.max_iter=8"])["id"] for k in runs}
    latencies: list[float] = []

    def run(key: str) -> list[dict]:
        with httpx.Client(base_url=base_url, timeout=60) as c:
            return [
                c.post(
                    f"/v1/sessions/{ids[key]}/frames", json={"points": p.tolist(), "frame": i}
                ).json()
                for i, p in enumerate(runs[key])
            ]

    with ThreadPoolExecutor(2) as pool:
        futures = {k: pool.submit(run, k) for k in runs}
        while not all(f.done() for f in futures.values()):
            t0 = time.perf_counter()
            assert client.get("/healthz").status_code == 200
            latencies.append(time.perf_counter() - t0)
            time.sleep(0.02)
        results = {k: f.result() for k, f in futures.items()}
    assert max(latencies) < 1.0, f"/healthz waited {max(latencies):.2f} s during fits"
    cfg = client.get("/v1/sessions/" + ids["a"]).json()
    assert cfg["frames"] == 3
    for k, res in results.items():
        want = _in_process(model, {"fit": {"max_iter": 8}}, runs[k])
        for got, w in zip(res, want, strict=True):
            assert got["session"] == ids[k]
            _same_pose(got["pose"], w)
        client.delete(f"/v1/sessions/{ids[k]}")


def test_frames_of_one_session_are_fitted_one_at_a_time(
    client: httpx.Client, base_url: str
) -> None:
    clouds = _clouds(2, seed=40)
    sid = _new_session(client, config=["fit.max_iter=4"])["id"]

    def post(i: int) -> httpx.Response:
        with httpx.Client(base_url=base_url, timeout=60) as cl:
            return cl.post(
                f"/v1/sessions/{sid}/frames", json={"points": clouds[i].tolist(), "frame": i}
            )

    with ThreadPoolExecutor(2) as pool:
        responses = list(pool.map(post, [0, 1]))
    ok = [r.json() for r in responses if r.status_code == 200]
    assert all(r.status_code == 409 for r in responses if r.status_code != 200), responses
    # each answer is its own frame's cloud, whichever request reached the session first
    for r in ok:
        assert r["cloud_points"] == len(clouds[r["frame"]])
    if len(ok) == 2:  # frame 0 first: the second one waited for it and warm-started from it
        assert [(r["frame"], r["pose"]["init"]) for r in ok] == [(0, "search"), (1, "warm")]
    assert client.get(f"/v1/sessions/{sid}").json()["frames"] == len(ok)
    client.delete(f"/v1/sessions/{sid}")


def test_frames_without_a_number_are_refused(client: httpx.Client, scene) -> None:  # type: ignore[no-untyped-def]
    """Issue 16 item 8: frames posted concurrently without ``frame`` were numbered by arrival
    (frame 1's images fitted as frame 0); the number is now required, and kept as given."""
    clouds = _clouds(2, seed=41)
    sid = _new_session(client, config=["fit.max_iter=4"])["id"]
    url = f"/v1/sessions/{sid}/frames"
    r = client.post(url, json={"points": clouds[0].tolist()})
    assert r.status_code == 422 and _detail(r).startswith("frame: required"), r.text
    sd = scene[0]
    s = _scene_session(client, scene)
    imgs = sd.read_images(0, s["cameras"])
    files = {c: (f"{c}.png", _png(imgs[c]), "image/png") for c in s["cameras"]}
    r = client.post(f"/v1/sessions/{s['id']}/frames", files=files)
    assert r.status_code == 422 and "frame: required" in _detail(r), r.text
    # a late frame is refused, not renumbered
    assert client.post(url, json={"points": clouds[1].tolist(), "frame": 1}).json()["frame"] == 1
    r = client.post(url, json={"points": clouds[0].tolist(), "frame": 0})
    assert r.status_code == 409 and "increasing" in _detail(r)
    assert client.get(url.rsplit("/", 1)[0]).json()["frames"] == 1
    for i in (sid, s["id"]):
        client.delete(f"/v1/sessions/{i}")


def test_malformed_multipart_is_a_4xx(client: httpx.Client) -> None:
    sid = _new_session(client)["id"]
    r = client.post(
        f"/v1/sessions/{sid}/frames",
        content=b"--x\r\n",
        headers={"content-type": "multipart/form-data"},
    )
    assert 400 <= r.status_code < 500, r.text
    assert _detail(r)
    client.delete(f"/v1/sessions/{sid}")


def test_a_fit_that_raises_leaves_the_session_usable(
    client: httpx.Client, model, monkeypatch: pytest.MonkeyPatch
) -> None:  # type: ignore[no-untyped-def]

    clouds = _clouds(3, seed=30)
    s = _new_session(client)
    other = _new_session(client)
    url = f"/v1/sessions/{s['id']}/frames"
    assert client.post(url, json={"points": clouds[0].tolist(), "frame": 0}).status_code == 200
    before = client.get(f"/v1/sessions/{s['id']}").json()

    def boom(*args: object, **kwargs: object) -> None:
        raise FloatingPointError("injected failure")

    from armtrack.tracker.fitting import sequence

    monkeypatch.setattr(sequence, "fit_arm", boom)
    r = client.post(url, json={"points": clouds[1].tolist(), "frame": 1})
    assert r.status_code == 500
    msg = _detail(r)
    assert "FloatingPointError: injected failure" in msg and "unchanged" in msg
    assert client.get(f"/v1/sessions/{s['id']}").json() == before
    monkeypatch.undo()
    poses = [
        client.post(url, json={"points": clouds[i].tolist(), "frame": i}).json()["pose"]
        for i in (1, 2)
    ]
    assert [p["frame"] for p in poses] == [1, 2] and [p["init"] for p in poses] == ["warm"] * 2
    want = _in_process(model, s["config"], clouds)
    for got, w in zip(poses, want[1:], strict=True):
        _same_pose(got, w)
    # the other session never noticed
    r = client.post(
        f"/v1/sessions/{other['id']}/frames", json={"points": clouds[0].tolist(), "frame": 0}
    )
    assert r.status_code == 200 and r.json()["pose"]["init"] == "search"
    for sid in (s["id"], other["id"]):
        client.delete(f"/v1/sessions/{sid}")


def test_a_session_refuses_a_lab_frame_model(model) -> None:  # type: ignore[no-untyped-def]
    """Issue 16 item 1: a lab-frame model was accepted and tracked 100% inverted."""
    import copy

    from armtrack.tracker.service import ServiceError
    from armtrack.tracker.service.schemas import SessionCreate
    from armtrack.tracker.service.sessions import build_session

    lab = copy.copy(model)
    lab.reference = "lab"
    req = SessionCreate(T_world_thorax=np.eye(4).tolist())
    with pytest.raises(ServiceError) as err:
        build_session(req, set(), {"lab": lab}, TrackConfig())
    assert err.value.status == 422
    assert "model 'lab'" in err.value.message and "ISB thorax frame" in err.value.message
    assert "IJ, PX, C7, T8" in err.value.message
    assert build_session(req, set(), {"ok": model}, TrackConfig()).limits_name == "ok"


def test_session_store_limit() -> None:
    from armtrack.tracker.service import ServiceError, SessionStore

    store = SessionStore(max_sessions=1)
    fake = type("S", (), {"id": "x"})()
    store.add(fake)  # type: ignore[arg-type]
    with pytest.raises(ServiceError) as err:
        store.add(type("S", (), {"id": "y"})())  # type: ignore[arg-type]
    assert err.value.status == 429 and "DELETE" in err.value.message
    assert store.remove("x") is fake and len(store) == 0


# ------------------------------------------------------------------------------------- CLI
def test_cli_limits_specs() -> None:
    from armtrack.tracker.cli.serve import parse_limits_specs

    assert parse_limits_specs(["a=x/m.json", "y/shoulder.json"]) == {
        "a": Path("x/m.json"),
        "shoulder": Path("y/shoulder.json"),
    }
    for bad, needle in ((["a=p", "a=q"], "given twice"), (["=p"], "NAME=MODEL.json")):
        with pytest.raises(ValueError, match=needle):
            parse_limits_specs(bad)


@pytest.mark.slow
def test_cli_serve_subprocess(model_path: Path, model, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from typer.testing import CliRunner

    from armtrack.cli import app

    bad = CliRunner().invoke(app, ["serve", "--limits", str(tmp_path / "missing.json")])
    assert bad.exit_code == 2 and "model file not found" in bad.output
    bad = CliRunner().invoke(app, ["serve", "--config", str(tmp_path / "none.yaml")])
    assert bad.exit_code == 2 and "config file not found" in bad.output
    exe = Path(sys.executable).with_name("armtrack")
    sock = _free_socket()
    port = sock.getsockname()[1]
    sock.close()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [
            str(exe),
            "serve",
            "--port",
            str(port),
            "--limits",
            f"mine={model_path}",
            "--max-request-mb",
            "1",
            "--log-level",
            "warning",
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 60
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10) as c:
            while True:
                try:
                    h = c.get("/healthz").json()
                    break
                except httpx.TransportError:
                    if proc.poll() is not None or time.monotonic() > deadline:
                        proc.kill()
                        _, err = proc.communicate(timeout=20)
                        raise AssertionError(f"armtrack serve did not answer: {err!r}") from None
                    time.sleep(0.1)
            assert list(h["models"]) == ["mine"] and h["torch_threads"] == 1
            assert h["max_request_bytes"] == 1024 * 1024
            q = _quats(20)
            r = c.post("/v1/limits/check", json={"quaternions": q.tolist()})
            assert r.json()["inside"] == model.contains(torch.from_numpy(q)).tolist()
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(20)
            raise AssertionError("armtrack serve did not stop on SIGTERM") from None


def _upper_clouds(n: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Clouds of the upper-body model's own exposed surface (a 25 mm grid) along a short motion,
    and the true joints ``(6, 3)`` of each frame."""
    import open3d as o3d

    from armtrack.limits.rotations import compose_swing_twist
    from armtrack.tracker.fitting.upper_body import UpperBodySizes
    from armtrack.tracker.fitting.upper_kinematics import UpperBodyParams, forward_upper_body
    from armtrack.tracker.fitting.upper_surface import surface_samples

    clouds, joints = [], []
    R = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
    from armtrack.limits.rotations import matrix_to_quaternion

    q = matrix_to_quaternion(R)
    rv = 2.0 * torch.atan2(q[1:].norm(), q[0]) * q[1:] / q[1:].norm()
    for k in range(n):
        p = UpperBodyParams(
            rv,
            torch.tensor([10.0 * k, 0.0, 50.0], dtype=torch.float64),
            compose_swing_twist(
                torch.tensor([50.0 + 3 * k, 30.0], dtype=torch.float64),
                torch.tensor([60.0, 80.0], dtype=torch.float64),
                torch.tensor([0.0, 10.0], dtype=torch.float64),
            ),
            torch.deg2rad(torch.tensor([70.0 - 5 * k, 50.0], dtype=torch.float64)),
            torch.zeros(2, dtype=torch.float64),
        )
        pose = forward_upper_body(p, UpperBodySizes())
        ss = surface_samples(pose, 14)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ss.points_mm[ss.exposed].numpy()))
        clouds.append(np.asarray(pc.voxel_down_sample(25.0).points))
        joints.append(pose.joints_mm.numpy())
    return clouds, joints


def test_upper_body_session_of_point_clouds(client: httpx.Client) -> None:
    """tracker=upper: no torso pose needed; the thorax and both arms are fitted from the points
    (searched on the first frame, warm after) close to the truth; bad bodies get a 422 naming
    the field."""
    clouds, joints = _upper_clouds(2)
    quick = ["track.search_keep=2", "track.max_points=600"]
    body = {"tracker": "upper", "sizes": {}, "config": quick}
    r = client.post("/v1/sessions", json=body)
    assert r.status_code == 201, r.text
    s = r.json()
    assert s["tracker"] == "upper" and s["prior"] == "limits" and s["limits"] == "quick"
    poses = []
    for i, c in enumerate(clouds):
        r = client.post(f"/v1/sessions/{s['id']}/frames", json={"points": c.tolist(), "frame": i})
        assert r.status_code == 200, r.text
        poses.append(r.json()["pose"])
    assert [p["init"] for p in poses] == ["search", "warm"]
    assert [p["status"] for p in poses] == ["ok", "ok"]
    for p, j in zip(poses, joints, strict=True):
        got = np.array(list(p["joints_mm"].values()))
        assert np.linalg.norm(got - j, axis=1).mean() < 15.0
    info = client.get(f"/v1/sessions/{s['id']}").json()
    assert info["tracker"] == "upper" and info["last_pose"]["frame"] == 1
    assert info["last_pose"] == poses[-1]
    # mistakes: an arm-only field, a torso pose missing for an arm session, a bad size
    for bad, field in (
        ({"tracker": "upper", "body": {}}, "body"),
        ({"tracker": "arm"}, "T_world_thorax"),
        ({"tracker": "upper", "sizes": {"upper_arm_length_mm": -3}}, "sizes"),
        (
            {"tracker": "upper", "limits": None, "config": ["track.fit.use_limits=true"]},
            "use_limits",
        ),
    ):
        r = client.post("/v1/sessions", json=bad)
        assert r.status_code == 422 and field in _detail(r), (bad, r.text)
