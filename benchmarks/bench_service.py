"""The tracking service on loopback: limit-query latency and the overhead of tracking over HTTP.

Starts ``armtrack serve`` as a subprocess on a free loopback port (stopped at the end, whatever
happens), then, with an httpx client (``TCP_NODELAY`` on):

* ``limits/check`` with ``--n`` (10,000) random quaternions, ``--requests`` times each way:
  **JSON end to end** (the client encodes the float64 array with :func:`orjson.dumps` — and,
  in a second row, with the standard library's :func:`json.dumps` — sends it,
  decodes the answer into numpy), JSON with the body encoded once beforehand (the server's
  share plus transport; also with values rounded to 6 decimals, half the bytes), and raw float32
  (``application/octet-stream`` + ``X-Shape``). The baselines are ``model.contains`` on the same
  batch in this process, and the server's own work done in-process (``orjson.loads`` → numpy →
  ``contains`` → ``orjson.dumps``).
* ``limits/project`` with ``--n-project`` (1,000) quaternions, against ``model.project``
  in-process.
* Tracking the bundled ``sample_scenes/inverted_arm``: ``--frames`` frame-sets (4 PNGs each, the
  files' bytes as a camera client would send them) posted as multipart to one session, against
  the same steps in-process (PNG decode + :func:`armtrack.tracker.sensing.pointcloud.frame_point_cloud` + one
  :func:`armtrack.tracker.stages.make_tracker` warm-started from the scene's truth at the first frame,
  same frames, same torso poses). Rounds alternate service / in-process (``--rounds``, best
  round kept); the **overhead ratio** is service time / in-process time over the frames (target
  ≤ 1.20). The poses of both must agree.

Latencies are wall-clock per request (p50 / p99 / mean, milliseconds). The server runs with
``--threads`` torch/OpenCV threads and this process uses the same for the baselines.

Usage::

    python benchmarks/bench_service.py [--requests 200] [--n 10000] [--n-project 1000]
        [--frames 10] [--rounds 2] [--threads 1] [--model MODEL.json]
        [--out results/bench_service.json]

Without ``--model`` the demo's model (``results/demo/shoulder_model.json``, from ``make demo``)
is used when present, else ``results/bench_track_model.json``, else a short fit of the default
synthetic subject is made and cached as ``results/bench_service_model.json`` (~20 s).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import orjson

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from armtrack.fileio import atomic_write  # noqa: E402

SCENE = REPO / "sample_scenes" / "inverted_arm"
QUICK_FIT = {"guided": {"steps": 80, "refine_rounds": 1}}
NODELAY = [(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)]


def model_path(arg: Path | None) -> Path:
    """The model file to serve (see the module docstring)."""
    if arg is not None:
        return arg
    for p in (
        REPO / "results" / "demo" / "shoulder_model.json",
        REPO / "results" / "bench_track_model.json",
    ):
        if p.is_file():
            return p
    path = REPO / "results" / "bench_service_model.json"
    if not path.is_file():
        from armtrack.limits.io import read_markers_csv
        from armtrack.limits.model import JointLimitModel
        from armtrack.limits.synth import write_synthetic_subject

        d = write_synthetic_subject(path.parent / "bench_service_subject", n_frames=6000)
        JointLimitModel.fit_markers(read_markers_csv(d / "trials.csv").markers, QUICK_FIT).save(
            path
        )
    return path


def stats_ms(seconds: list[float]) -> dict[str, float]:
    """p50 / p99 / mean / min in milliseconds of a list of durations in seconds."""
    a = np.asarray(seconds) * 1e3
    return {
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "mean_ms": float(a.mean()),
        "min_ms": float(a.min()),
        "count": len(a),
    }


class Server:
    """``armtrack serve`` in a subprocess on a free port; a context manager that always stops it."""

    def __init__(self, model: Path, threads: int) -> None:
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        self.port = s.getsockname()[1]
        s.close()
        self.cmd = [
            sys.executable,
            "-c",
            "from armtrack.cli import main; main()",
            "serve",
            "--port",
            str(self.port),
            "--limits",
            f"bench={model}",
            "--threads",
            str(threads),
            "--log-level",
            "warning",
        ]
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> Server:
        import httpx

        self.proc = subprocess.Popen(self.cmd, cwd=REPO, stdout=subprocess.DEVNULL)
        deadline = time.monotonic() + 120
        while True:
            try:
                httpx.get(self.url + "/healthz", timeout=2).raise_for_status()
                return self
            except httpx.TransportError:
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    self.__exit__()
                    raise SystemExit("bench_service: the server did not start") from None
                time.sleep(0.1)

    def __exit__(self, *exc: object) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


def median_parts(rows: list[dict[str, float]]) -> dict[str, float]:
    """Median per stage (``decode``, ``stereo``, ``fit``) in milliseconds."""
    return {k: round(float(np.median([r[k] for r in rows])) * 1e3, 1) for k in rows[0]}


def time_requests(fn, count: int, budget_s: float) -> list[float]:  # type: ignore[no-untyped-def]
    """Durations of up to ``count`` calls of ``fn`` (stops early after ``budget_s``)."""
    out: list[float] = []
    fn()  # warm-up, not timed
    end = time.monotonic() + budget_s
    for _ in range(count):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
        if time.monotonic() > end:
            break
    return out


def bench_limits(client, model, args) -> list[dict]:  # type: ignore[no-untyped-def]
    import torch

    from armtrack.limits.rotations import random_quaternion

    g = torch.Generator().manual_seed(0)
    q = random_quaternion(args.n, generator=g, dtype=torch.float64).numpy()
    want = model.contains(torch.from_numpy(q)).numpy()
    rows = []

    def check_json_e2e() -> None:
        body = orjson.dumps({"quaternions": q}, option=orjson.OPT_SERIALIZE_NUMPY)
        r = client.post(
            "/v1/limits/check", content=body, headers={"content-type": "application/json"}
        )
        inside = np.asarray(orjson.loads(r.content)["inside"])
        assert r.status_code == 200 and np.array_equal(inside, want), r.text[:200]

    def check_json_e2e_stdlib() -> None:
        body = json.dumps({"quaternions": q.tolist()})
        r = client.post(
            "/v1/limits/check", content=body, headers={"content-type": "application/json"}
        )
        inside = np.asarray(r.json()["inside"])
        assert r.status_code == 200 and np.array_equal(inside, want), r.text[:200]

    pre = json.dumps({"quaternions": q.tolist()}).encode()

    def check_json_pre() -> None:
        r = client.post(
            "/v1/limits/check", content=pre, headers={"content-type": "application/json"}
        )
        assert r.status_code == 200 and len(r.json()["inside"]) == args.n

    pre6 = json.dumps({"quaternions": q.round(6).tolist()}).encode()

    def check_json_pre6() -> None:
        r = client.post(
            "/v1/limits/check", content=pre6, headers={"content-type": "application/json"}
        )
        assert r.status_code == 200 and len(r.json()["inside"]) == args.n

    raw = q.astype("<f4").tobytes()
    shape = {"content-type": "application/octet-stream", "x-shape": f"{args.n},4"}

    def check_raw() -> None:
        r = client.post("/v1/limits/check", content=raw, headers=shape)
        assert r.status_code == 200 and len(r.json()["inside"]) == args.n

    t = torch.from_numpy(q)

    def in_process() -> None:
        model.contains(t)

    def server_work() -> None:
        a = np.asarray(orjson.loads(pre)["quaternions"], dtype=np.float64)
        a = a / np.linalg.norm(a, axis=1, keepdims=True)
        orjson.dumps(
            {"inside": model.contains(torch.from_numpy(a)).numpy()},
            option=orjson.OPT_SERIALIZE_NUMPY,
        )

    for name, fn in (
        ("check, JSON end to end (client encodes + decodes with orjson)", check_json_e2e),
        ("check, JSON end to end (client uses the stdlib json)", check_json_e2e_stdlib),
        ("check, JSON, body encoded beforehand", check_json_pre),
        ("check, JSON of 6-decimal values, encoded beforehand", check_json_pre6),
        ("check, octet-stream float32", check_raw),
        ("baseline: model.contains in-process", in_process),
        ("baseline: server's work in-process (parse+contains+dump)", server_work),
    ):
        d = time_requests(fn, args.requests, args.budget_s)
        rows.append({"op": name, "n": args.n, **stats_ms(d)})
    enc = time_requests(lambda: json.dumps({"quaternions": q.tolist()}), 20, args.budget_s)
    rows.append({"op": "client json.dumps of the 10k body alone", "n": args.n, **stats_ms(enc)})

    qp = q[: args.n_project]
    body_p = json.dumps({"quaternions": qp.tolist()}).encode()

    def project() -> None:
        r = client.post(
            "/v1/limits/project", content=body_p, headers={"content-type": "application/json"}
        )
        assert r.status_code == 200, r.text[:200]
        np.asarray(r.json()["quaternions"])

    tp = torch.from_numpy(qp)
    for name, fn in (
        ("project, JSON", project),
        ("baseline: model.project in-process", lambda: model.project(tp)),
    ):
        d = time_requests(fn, args.project_requests, args.budget_s)
        rows.append({"op": name, "n": args.n_project, **stats_ms(d)})
    return rows


def bench_tracking(client, model, args) -> dict:  # type: ignore[no-untyped-def]
    import cv2

    from armtrack.tracker.fitting.body import ArmBody
    from armtrack.tracker.fitting.sequence import TrackConfig
    from armtrack.tracker.sensing.pointcloud import frame_point_cloud
    from armtrack.tracker.stages import make_tracker
    from armtrack.tracker.synthetic.scene_dir import SceneDir

    sd = SceneDir(SCENE)
    rig = sd.rig()
    truth = sd.read_truth()
    cams = sorted({c for pair in rig.pairs for c in pair})
    frames = sd.frames(cams[0])[: args.frames]
    files = {f: {c: sd.image_path(c, f).read_bytes() for c in cams} for f in frames}
    T = {f: truth.T_world_thorax[truth.index(f)] for f in frames}
    i0 = truth.index(frames[0])
    init = (truth.shoulder_q[i0], float(truth.elbow_flexion_deg[i0]))
    cfg = TrackConfig()
    viewpoints = np.stack([c.center_mm for c in rig.cameras])

    def service_round() -> tuple[list[float], list[dict]]:
        r = client.post(
            "/v1/sessions",
            json={
                "calibration": sd.calibration_yaml.read_text(),
                "T_world_thorax": T[frames[0]].tolist(),
                "initial_pose": {
                    "shoulder_quaternion_wxyz": init[0].tolist(),
                    "elbow_flexion_deg": init[1],
                },
            },
        )
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        times, poses = [], []
        server_s.clear()
        for f in frames:
            t0 = time.perf_counter()
            r = client.post(
                f"/v1/sessions/{sid}/frames",
                files={c: (f"{c}.png", files[f][c], "image/png") for c in cams},
                data={"frame": str(f), "T_world_thorax": json.dumps(T[f].tolist())},
            )
            out = r.json()
            times.append(time.perf_counter() - t0)
            assert r.status_code == 200, r.text
            poses.append(out["pose"])
            server_s.append(out["timings_s"])
        client.delete(f"/v1/sessions/{sid}")
        return times, poses

    parts: list[dict[str, float]] = []

    def in_process_round() -> tuple[list[float], list[dict]]:
        tr = make_tracker(ArmBody(), cfg.fit, model, viewpoints_mm=viewpoints, truth_init=init)
        times, poses = [], []
        parts.clear()
        for f in frames:
            t0 = time.perf_counter()
            imgs = {
                c: cv2.cvtColor(
                    cv2.imdecode(np.frombuffer(files[f][c], np.uint8), cv2.IMREAD_COLOR),
                    cv2.COLOR_BGR2RGB,
                )
                for c in cams
            }
            t1 = time.perf_counter()
            pts = frame_point_cloud(imgs, rig, cfg.stereo).points
            t2 = time.perf_counter()
            pose = tr.step(f, pts, T[f]).to_dict()
            times.append(time.perf_counter() - t0)
            parts.append({"decode": t1 - t0, "stereo": t2 - t1, "fit": times[-1] - (t2 - t0)})
            poses.append(pose)
        return times, poses

    server_s: list[dict[str, float]] = []
    svc_best: list[float] | None = None
    svc_server: list[dict[str, float]] = []
    loc_parts: list[dict[str, float]] = []
    loc_best: list[float] | None = None
    svc_poses = loc_poses = None
    for _ in range(args.rounds):
        st, svc_poses = service_round()
        lt, loc_poses = in_process_round()
        if svc_best is None or sum(st) < sum(svc_best):
            svc_best, svc_server = st, list(server_s)
        if loc_best is None or sum(lt) < sum(loc_best):
            loc_best, loc_parts = lt, list(parts)
    assert svc_best is not None and loc_best is not None and svc_poses and loc_poses
    diff = max(
        float(np.max(np.abs(np.asarray(a["elbow_mm"]) - np.asarray(b["elbow_mm"]))))
        for a, b in zip(svc_poses, loc_poses, strict=True)
    )
    return {
        "frames": len(frames),
        "cameras": len(cams),
        "bytes_per_frame_set": int(
            np.mean([sum(len(b) for b in files[f].values()) for f in frames])
        ),
        "service_s": sum(svc_best),
        "in_process_s": sum(loc_best),
        "overhead_ratio": sum(svc_best) / sum(loc_best),
        "service_per_frame": stats_ms(svc_best),
        "service_per_frame_ms": [round(x * 1e3, 1) for x in svc_best],
        "server_reported_median_ms": median_parts(svc_server),
        "in_process_median_ms": median_parts(loc_parts),
        "in_process_per_frame_ms": [round(x * 1e3, 1) for x in loc_best],
        "in_process_per_frame": stats_ms(loc_best),
        "inits": [p["init"] for p in svc_poses],
        "max_elbow_difference_mm": diff,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--requests", type=int, default=200, help="check requests per variant")
    ap.add_argument("--n", type=int, default=10_000, help="quaternions per check request")
    ap.add_argument("--n-project", type=int, default=1000, help="quaternions per project")
    ap.add_argument("--project-requests", type=int, default=50)
    ap.add_argument("--frames", type=int, default=10, help="frame-sets tracked per round")
    ap.add_argument("--rounds", type=int, default=2, help="service / in-process rounds")
    ap.add_argument("--threads", type=int, default=1, help="torch/OpenCV threads, both sides")
    ap.add_argument("--budget-s", type=float, default=60.0, help="time cap per measurement")
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=REPO / "results" / "bench_service.json")
    args = ap.parse_args()

    import cv2
    import httpx
    import torch

    from armtrack.tracker.stages import load_limits_model

    path = model_path(args.model)
    model = load_limits_model(path)
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    ident = torch.zeros(50_000, 4, dtype=torch.float64)
    ident[:, 0] = 1.0
    model.contains(ident)  # the lookup grid, as the server builds it at start
    with (
        Server(path, args.threads) as server,
        httpx.Client(
            base_url=server.url, timeout=120, transport=httpx.HTTPTransport(socket_options=NODELAY)
        ) as client,
    ):
        health = client.get("/healthz").json()
        limit_rows = bench_limits(client, model, args)
        tracking = bench_tracking(client, model, args)
    doc = {
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "server_torch_threads": health["torch_threads"],
            "cpus": os.cpu_count(),
            "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
        },
        "args": {k: str(v) for k, v in vars(args).items()},
        "model": str(path),
        "limits": limit_rows,
        "tracking": tracking,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(args.out) as f:
        json.dump(doc, f, indent=1)
        f.write("\n")

    print(f"limits queries over loopback (model {path.name}, {args.threads} thread(s)):")
    print(f"| {'operation':<58} | {'n':>6} | {'p50 ms':>7} | {'p99 ms':>7} | {'mean ms':>7} |")
    print(f"|{'-' * 60}|{'-' * 8}|{'-' * 9}|{'-' * 9}|{'-' * 9}|")
    for r in limit_rows:
        print(
            f"| {r['op']:<58} | {r['n']:>6} | {r['p50_ms']:>7.1f} | {r['p99_ms']:>7.1f} "
            f"| {r['mean_ms']:>7.1f} |"
        )
    t = tracking
    print(
        f"\ntracking {t['frames']} frame-sets of {SCENE.name} ({t['cameras']} PNGs, "
        f"{t['bytes_per_frame_set'] / 1e6:.1f} MB each): service {t['service_s']:.2f} s "
        f"(p50 {t['service_per_frame']['p50_ms']:.0f} ms/frame), in-process "
        f"{t['in_process_s']:.2f} s (p50 {t['in_process_per_frame']['p50_ms']:.0f} ms/frame), "
        f"overhead ratio {t['overhead_ratio']:.3f} (target <= 1.20); poses agree within "
        f"{t['max_elbow_difference_mm']:.2g} mm"
    )
    print(
        f"median ms per stage: server {t['server_reported_median_ms']}, "
        f"in-process {t['in_process_median_ms']}"
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
