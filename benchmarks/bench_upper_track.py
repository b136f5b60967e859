"""Upper-body tracker: where a frame-set's time goes, and what the priors cost.

On a rendered upper-body scene (default: all 48 frames of ``sample_scenes/upper_reach``, rendered
into ``results/scenes/upper_reach`` when missing), per frame-set: PNG decoding, stereo (rectify,
match, fuse, filter), background removal, and the fit (warm-started; the first frame's search
and the size calibration are timed apart). Then the whole pipeline on the clock, with the clouds
made in the tracker's process and by a worker process alongside the fit (``CloudPipeline``). The fit runs with the priors on and off on the same
body clouds and sizes, in interleaved rounds (best of ``--repeat``), so the priors' cost is a
ratio measured in one run. Prints a table and writes JSON (``--out``).

Usage::

    python benchmarks/bench_upper_track.py [--scene DIR] [--frames 0:48] [--repeat 2]
        [--model MODEL.json] [--threads 1] [--out results/bench_upper_track.json]

Without ``--model`` a quick right-shoulder model of the default synthetic subject is fitted
(seconds). Nothing here reads the truth except the MPJPE column (scoring).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from armtrack.fileio import atomic_write  # noqa: E402


def _model(path: str | None):  # type: ignore[no-untyped-def]
    import torch

    from armtrack.limits.model import JointLimitModel
    from armtrack.limits.synth import SyntheticSubject

    if path is not None:
        return JointLimitModel.load(path)
    q = SyntheticSubject().sample_valid(5000, torch.Generator().manual_seed(0))
    return JointLimitModel.fit(q, {"guided": {"steps": 120, "refine_rounds": 0}})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default=str(REPO / "results" / "scenes" / "upper_reach"))
    ap.add_argument("--frames", default="0:48")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--model", default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(REPO / "results" / "bench_upper_track.json"))
    args = ap.parse_args()

    from armtrack.threads import set_threads

    set_threads(args.threads, opencv=True)
    from armtrack.tracker.fitting.upper_calibrate import calibrate_sizes
    from armtrack.tracker.fitting.upper_metrics import upper_body_metrics
    from armtrack.tracker.fitting.upper_track import track_upper_clouds
    from armtrack.tracker.sensing.pointcloud import frame_point_cloud
    from armtrack.tracker.sensing.segment import remove_background
    from armtrack.tracker.stages.upper_track import (
        estimate_track,
        load_upper_run_config,
        truth_track,
    )
    from armtrack.tracker.synthetic.frame_range import parse_frame_range
    from armtrack.tracker.synthetic.scene_dir import SceneDir

    scene = Path(args.scene)
    if not (scene / "calibration.yaml").is_file():
        from armtrack.tracker.stages.scenes import render_scene_file

        print(f"rendering {scene} …", flush=True)
        render_scene_file(
            REPO / "sample_scenes" / "upper_reach" / "scene.yaml",
            scene,
            frames=args.frames,
            depth=False,
        )
    sd = SceneDir(scene)
    rig = sd.rig()
    frames = [f for f in parse_frame_range(args.frames, max(sd.frames()) + 1) if f in sd.frames()]
    cfg = load_upper_run_config()
    cams = sorted({c for p in rig.pairs for c in p})
    secs: dict[str, list[float]] = {"decode": [], "stereo": [], "segment": []}
    clouds = []
    for f in frames:
        t0 = time.perf_counter()
        images = sd.read_images(f, cams)
        t1 = time.perf_counter()
        cloud = frame_point_cloud(images, rig, cfg.stereo)
        t2 = time.perf_counter()
        seg = remove_background(cloud.points, rig, cfg.segment)
        t3 = time.perf_counter()
        secs["decode"].append(t1 - t0)
        secs["stereo"].append(t2 - t1)
        secs["segment"].append(t3 - t2)
        clouds.append((f, np.asarray(cloud.points)[seg.kept]))
    model = _model(args.model)
    view = np.stack([c.center_mm for c in rig.cameras])
    t0 = time.perf_counter()
    calib = calibrate_sizes(clouds, cfg.track, cfg.calibration, model, viewpoints_mm=view)
    calib_s = time.perf_counter() - t0
    truth, _ = truth_track(sd, frames) if sd.truth_json.is_file() else (None, None)
    runs: dict[str, dict[str, float]] = {}
    for _ in range(args.repeat):
        for name, use in (("limits", True), ("no_limits", False)):
            c = load_upper_run_config(None, [f"track.fit.use_limits={str(use).lower()}"])
            poses = track_upper_clouds(clouds, calib.sizes, c.track, model, viewpoints_mm=view)
            warm = [p.fit_time_s for p in poses if p.init == "warm"]
            row = {
                "search_s": float(poses[0].fit_time_s),
                "warm_fit_s_median": float(np.median(warm)) if warm else float("nan"),
                "warm_fit_s_mean": float(np.mean(warm)) if warm else float("nan"),
                "fit_fps": len(poses) / sum(p.fit_time_s for p in poses),
                "warm_fit_fps": len(warm) / sum(warm) if warm else float("nan"),
                "iterations_mean": float(np.mean([p.iterations for p in poses])),
            }
            if truth is not None:
                m = upper_body_metrics(estimate_track(poses), truth)
                row["mpjpe_mm"] = float(m["mpjpe_mm"]["mean"])
            best = runs.get(name)
            if best is None or row["warm_fit_s_mean"] < best["warm_fit_s_mean"]:
                runs[name] = row
    per_set = {k: float(np.median(v)) for k, v in secs.items()}
    fit_s = runs["limits"]["warm_fit_s_mean"]
    e2e = per_set["decode"] + per_set["stereo"] + per_set["segment"] + fit_s
    # the whole pipeline on the clock: images -> clouds -> fits, the clouds made in this process
    # one after the other (0) or by a worker process while the tracker fits (1)
    from armtrack.tracker.fitting.upper_track import UpperBodyTracker
    from armtrack.tracker.stages.body_clouds import CloudPipeline

    wall: dict[str, float] = {}
    for workers in (0, 1):
        pipe = CloudPipeline(sd, rig, cfg, None, None, workers=workers)
        pipe.wait_ready()  # the worker's start-up (a few seconds, once per run) is not timed
        tracker = UpperBodyTracker(calib.sizes, cfg.track, model, viewpoints_mm=view)
        t0 = time.perf_counter()
        pipe.start(frames)
        try:
            for f, pts in pipe:
                tracker.step(f, pts)
        finally:
            pipe.close()
        wall[f"workers_{workers}"] = len(frames) / (time.perf_counter() - t0)
    doc = {
        "scene": str(scene),
        "frames": len(frames),
        "threads": args.threads,
        "machine": {"python": platform.python_version(), "cpus": _cpus()},
        "per_frame_set_s_median": per_set,
        "calibration_s": calib_s,
        "runs": runs,
        "prior_cost": runs["limits"]["warm_fit_s_mean"] / runs["no_limits"]["warm_fit_s_mean"] - 1,
        "end_to_end_fps": 1.0 / e2e,
        "end_to_end_fps_measured": wall,
    }
    print(f"{scene.name}, {len(frames)} frames, {args.threads} thread(s), cpus {_cpus()}")
    print("stage                       seconds")
    for k, v in per_set.items():
        print(f"  {k:<25} {v:8.3f}  (median per frame-set)")
    print(f"  {'size calibration':<25} {calib_s:8.1f}  (once, {len(calib.frames)} frames)")
    for name, r in runs.items():
        print(
            f"  fit, {name:<20} {r['warm_fit_s_mean']:8.3f}  (mean warm frame; search "
            f"{r['search_s']:.1f} s; {r['fit_fps']:.2f} frames/s overall, {r['warm_fit_fps']:.2f} "
            f"warm; "
            f"{r['iterations_mean']:.1f} iterations; MPJPE {r.get('mpjpe_mm', float('nan')):.1f} mm)"
        )
    print(f"priors' cost: {100 * doc['prior_cost']:+.1f}% of the warm fit time")
    print(
        f"end to end (decode + stereo + background + warm fit, stage medians summed): "
        f"{doc['end_to_end_fps']:.2f} frame-sets/s"
    )
    print(
        f"end to end on the clock ({len(frames)} frames incl. the first frame's search; the "
        f"worker's start-up not timed): "
        f"{wall['workers_0']:.2f} frame-sets/s in one process, {wall['workers_1']:.2f} with the "
        f"clouds made by a worker process ({wall['workers_1'] / wall['workers_0']:.2f}x)"
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(out) as fh:
        json.dump(doc, fh, indent=1)
    print(f"wrote {out}")


def _cpus() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


if __name__ == "__main__":
    main()
