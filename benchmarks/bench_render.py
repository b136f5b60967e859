"""Renderer throughput: frame sets (4 cameras × 640×480) per second, and PNG sizes.

The scene is a posed right arm made of the renderer's own primitives (a torso ellipsoid, a head,
upper-arm and forearm capsules, a hand ellipsoid) about 2 m from the cameras of
``configs/rigs/default.yaml``; the arm moves through a few shoulder/elbow poses.

Each frame is rendered by :func:`armtrack.tracker.synthetic.render.render_views` (cached background, rays cast only
where the body can be) and by the plain reference path ``_render_views_reference`` (every ray into
the whole scene, every pixel shaded), alternately in the same run, so the speed-up is measured
under the same machine load; the two must give identical images, depths and labels.

Usage::

    python benchmarks/bench_render.py [--frames 8] [--rig configs/rigs/default.yaml] [--out results/bench_render.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from armtrack.tracker.sensing.cameras import Rig, load_rig  # noqa: E402
from armtrack.tracker.synthetic.render import (  # noqa: E402
    BackgroundConfig,
    Primitive,
    _render_views_reference,
    render_views,
)


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(axis, float).reshape(3, 1) / np.linalg.norm(axis) * angle)[0]


def _frame(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def arm_scene(i: int, n: int) -> list[Primitive]:
    """Frame ``i`` of ``n``: torso + head + a right arm (shoulder at the origin) that raises and bends.

    World frame of :mod:`armtrack.tracker.sensing.cameras`: mm, Z up, the subject faces +Y, its right is +X.
    """
    s = i / max(n - 1, 1)
    elev = np.radians(20 + 70 * s)  # upper arm elevation from hanging
    plane = np.radians(30 + 40 * s)  # from the side (+X) toward the front (+Y)
    flex = np.radians(10 + 90 * np.sin(np.pi * s))  # elbow flexion
    hang = np.array([0.0, 0.0, -1.0])
    side = np.array([np.cos(plane), np.sin(plane), 0.0])
    ua = np.cos(elev) * hang + np.sin(elev) * side
    # forearm: bend the upper-arm direction toward the front/up about the elbow axis
    axis = np.cross(ua, np.array([0.0, 1.0, 0.3]))
    axis /= np.linalg.norm(axis)
    fa = _rot(axis, -flex) @ ua

    def along(x: np.ndarray) -> np.ndarray:  # a rotation whose local +x is x
        x = x / np.linalg.norm(x)
        a = np.array([0.0, 0.0, 1.0]) if abs(x[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        y = np.cross(a, x)
        y /= np.linalg.norm(y)
        return np.stack([x, y, np.cross(x, y)], axis=1)

    elbow = ua * 290.0
    wrist = elbow + fa * 260.0
    return [
        Primitive(
            "torso",
            1,
            "ellipsoid",
            _frame(np.eye(3), np.array([-190.0, -40.0, -260.0])),
            (190.0, 120.0, 330.0),
            11,
        ),
        Primitive(
            "head", 1, "sphere", _frame(np.eye(3), np.array([-190.0, -20.0, 230.0])), (105.0,), 12
        ),
        Primitive("upper_arm", 2, "capsule", _frame(along(ua), np.zeros(3)), (48.0, 290.0), 21),
        Primitive("forearm", 3, "capsule", _frame(along(fa), elbow), (38.0, 260.0), 31),
        Primitive(
            "hand", 4, "ellipsoid", _frame(along(fa), wrist + fa * 85.0), (85.0, 45.0, 22.0), 41
        ),
    ]


def _same(a: dict, b: dict) -> bool:  # type: ignore[type-arg]
    return all(
        np.array_equal(a[k].rgb, b[k].rgb)
        and np.array_equal(a[k].depth_mm, b[k].depth_mm)
        and np.array_equal(a[k].part_id, b[k].part_id)
        for k in a
    )


def bench(rig: Rig, frames: int, background: BackgroundConfig) -> dict[str, dict[str, float]]:
    """Median timings of the fast and the reference renderer, alternating frame by frame."""
    paths = {"reference": _render_views_reference, "fast": render_views}
    for f in paths.values():
        f(arm_scene(0, frames), rig, background=background)  # warm caches
    times: dict[str, list[float]] = {k: [] for k in paths}
    sizes = []
    for i in range(frames):
        views = {}
        for k in paths if i % 2 else reversed(paths):  # alternate who goes first
            t0 = time.perf_counter()
            views[k] = paths[k](arm_scene(i, frames), rig, background=background)
            times[k].append(time.perf_counter() - t0)
        if not _same(views["fast"], views["reference"]):
            raise SystemExit(f"frame {i}: the fast renderer differs from the reference")
        for v in views["fast"].values():
            _ok, buf = cv2.imencode(
                ".png", cv2.cvtColor(v.rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 3]
            )
            sizes.append(len(buf))
    out = {}
    for k, ts in times.items():
        t = float(np.median(ts))
        out[k] = {
            "frame_sets_per_s": 1.0 / t,
            "ms_per_frame_set": 1000.0 * t,
            "ms_per_view": 1000.0 * t / len(rig),
            "png_kb_per_image": float(np.mean(sizes)) / 1024,
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--rig", type=Path, default=REPO / "configs" / "rigs" / "default.yaml")
    ap.add_argument("--out", type=Path, default=REPO / "results" / "bench_render.json")
    args = ap.parse_args()
    rig = load_rig(args.rig)
    load_before = os.getloadavg()[0]
    rows = {
        "background": bench(rig, args.frames, BackgroundConfig()),
        "no background": bench(rig, args.frames, BackgroundConfig(enabled=False)),
    }
    load_after = os.getloadavg()[0]
    size = f"{len(rig)}x{rig.cameras[0].width}x{rig.cameras[0].height}"
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(
        f"render benchmark: {size}, {args.frames} frame sets, {platform.processor() or platform.machine()}, "
        f"{cpus} CPUs, load average {load_before:.1f} → {load_after:.1f}"
    )
    print(f"{'scene':<16}{'path':<11}{'sets/s':>8}{'ms/set':>9}{'ms/view':>9}{'PNG kB':>9}")
    for k, r in rows.items():
        for path, m in r.items():
            print(
                f"{k:<16}{path:<11}{m['frame_sets_per_s']:>8.2f}{m['ms_per_frame_set']:>9.0f}{m['ms_per_view']:>9.0f}{m['png_kb_per_image']:>9.0f}"
            )
        speedup = r["fast"]["frame_sets_per_s"] / r["reference"]["frame_sets_per_s"]
        print(f"{'':<16}{'speed-up':<11}{speedup:>7.1f}×")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "cameras": size,
                "frames": args.frames,
                "cpus": cpus,
                "load_average": [load_before, load_after],
                "results": rows,
            },
            indent=1,
        )
        + "\n"
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
