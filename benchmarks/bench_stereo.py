"""Stereo + fusion + filtering throughput and depth accuracy on rendered frame sets.

Renders a posed right arm (the scene of ``bench_render.py``) from the 4 cameras of
``configs/rigs/default.yaml`` (640×480, two stereo pairs, ~2 m), then runs
:func:`armtrack.tracker.sensing.pointcloud.frame_point_cloud` under several configurations in the same run:
SGBM 3-way vs full SGBM, open3d filtering on vs off, the left–right check (SGBM's internal one vs
a right-view matcher), half vs full matching resolution, and scenes with and without background
and with sensor noise. Depth error is :func:`armtrack.tracker.sensing.stereo.depth_errors` (each pair's disparity
against the rendered depth on arm pixels of the left rectified view), pooled over pairs and frames.

Usage::

    python benchmarks/bench_stereo.py [--frames 8] [--repeat 3] [--out results/bench_stereo.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_render import arm_scene  # noqa: E402

from armtrack.tracker.sensing.cameras import load_rig  # noqa: E402
from armtrack.tracker.sensing.pointcloud import frame_point_cloud  # noqa: E402
from armtrack.tracker.sensing.stereo import StereoConfig, depth_errors, summarize_errors  # noqa: E402
from armtrack.tracker.synthetic.render import BackgroundConfig, render_views  # noqa: E402

CONFIGS: dict[str, dict] = {
    "default (3way, x0.5, internal LR, filters)": {},
    "sgbm full mode": {"mode": "sgbm"},
    "no open3d filtering": {"filter_cloud": False},
    "right-matcher LR check": {"lr_check": "right_matcher"},
    "open3d normals": {"normals": "open3d"},
    "full resolution": {"scale": 1.0},
    "full resolution, sgbm full mode": {"scale": 1.0, "mode": "sgbm"},
}
SCENES: dict[str, dict] = {
    "no background": {"background": BackgroundConfig(enabled=False)},
    "noise 2 + blur 0.7": {"noise_sigma": 2.0, "blur_sigma": 0.7},
}


def surface_trees(frames: list[dict], rig) -> list:
    """Per frame, a k-d tree of the true surface points (all cameras' depth, labelled pixels)."""
    from scipy.spatial import cKDTree

    trees = []
    for views in frames:
        pts = []
        for cam in rig:
            v = views[cam.name]
            o, d = cam.rays()
            m = (v.part_id > 0) & (v.depth_mm > 0)
            pts.append(o[m] + v.depth_mm[m, None] * d[m])
        trees.append(cKDTree(np.concatenate(pts)))
    return trees


def run(frames: list[dict], rig, cfg: StereoConfig, repeat: int) -> dict:
    frame_point_cloud({n: v.rgb for n, v in frames[0].items()}, rig, cfg)  # warm the caches
    totals, cpu, stages, errs, n_scored, n_points, far = [], [], {}, [], 0, [], []
    trees = surface_trees(frames, rig)
    for views, tree in zip(frames, trees, strict=True):
        imgs = {n: v.rgb for n, v in views.items()}
        best = None
        for _ in range(repeat):
            t0, c0 = time.perf_counter(), time.process_time()
            cloud = frame_point_cloud(imgs, rig, cfg)
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            if best is None or dt < best[0]:
                best = (dt, dc, cloud)
        dt, dc, cloud = best
        totals.append(dt)
        cpu.append(dc)
        for k, v in cloud.timings.items():
            stages.setdefault(k, []).append(v)
        n_points.append(len(cloud.points))
        far.append(float((tree.query(cloud.points)[0] > 20.0).mean()) if len(cloud.points) else 0.0)
        for r in cloud.pairs:
            v = views[r.calib.left.name]
            e, n = depth_errors(r.disparity, r.calib, v.depth_mm, v.part_id)
            errs.append(e)
            n_scored += n
    q = summarize_errors(np.concatenate(errs), n_scored)
    return {
        "frame_sets_per_s": 1.0 / float(np.median(totals)),
        "ms_per_frame_set": 1000 * float(np.median(totals)),
        "cpu_ms_per_frame_set": 1000 * float(np.median(cpu)),
        "stage_ms": {k: 1000 * float(np.median(v)) for k, v in stages.items()},
        "points": float(np.mean(n_points)),
        "cloud_outliers_20mm": float(np.mean(far)),
        **q,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument(
        "--repeat", type=int, default=3, help="timing repeats per frame (the best counts)"
    )
    ap.add_argument("--rig", type=Path, default=REPO / "configs" / "rigs" / "default.yaml")
    ap.add_argument("--out", type=Path, default=REPO / "results" / "bench_stereo.json")
    args = ap.parse_args()
    rig = load_rig(args.rig)
    scene = [render_views(arm_scene(i, args.frames), rig) for i in range(args.frames)]
    rows = {}
    for name, kw in CONFIGS.items():
        rows[name] = run(scene, rig, StereoConfig(**kw), args.repeat)
    for name, kw in SCENES.items():
        frames = [
            render_views(arm_scene(i, args.frames), rig, seed=i, **kw) for i in range(args.frames)
        ]
        rows[f"scene: {name}"] = run(frames, rig, StereoConfig(), args.repeat)
    size = f"{len(rig)}x{rig.cameras[0].width}x{rig.cameras[0].height}, {len(rig.pairs)} pairs"
    print(
        f"stereo benchmark: {size}, {args.frames} frame sets (best of {args.repeat}), {platform.machine()}"
    )
    head = f"{'configuration':<44}{'sets/s':>7}{'ms':>6}{'cpu ms':>7}{'match':>7}{'filt':>6}{'med mm':>8}{'p90 mm':>8}{'compl':>7}{'points':>8}{'>20mm':>7}"
    print(head)
    print("-" * len(head))
    for name, r in rows.items():
        st = r["stage_ms"]
        filt = sum(st.get(k, 0.0) for k in ("roi", "voxel", "outliers", "normals"))
        print(
            f"{name:<44}{r['frame_sets_per_s']:>7.1f}{r['ms_per_frame_set']:>6.0f}{r['cpu_ms_per_frame_set']:>7.0f}{st['match'] + st['lr_check']:>7.0f}"
            f"{filt:>6.0f}{r['median_mm']:>8.1f}{r['p90_mm']:>8.1f}{100 * r['completeness']:>6.0f}%{r['points']:>8.0f}{100 * r['cloud_outliers_20mm']:>6.1f}%"
        )
    print("targets: >= 10 sets/s; median <= 10 mm, p90 <= 25 mm, completeness >= 80% (arm pixels)")
    print(
        "sets/s and ms: wall clock (best of the repeats, median over frames); cpu ms: process CPU time of"
    )
    print(
        "the same run, all threads (on a busy machine the wall clock overstates the cost; cpu ms is an"
    )
    print(
        "upper bound of the wall time on an idle machine where the work runs on one core or more)"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "rig": str(args.rig),
        "frames": args.frames,
        "default_config": dataclasses.asdict(StereoConfig()),
        "results": rows,
    }
    args.out.write_text(json.dumps(doc, indent=1, default=float) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
