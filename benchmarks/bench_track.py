"""Tracker throughput and accuracy: with vs without the joint-limit prior, and the ablations.

For each scene (the bundled ``sample_scenes/inverted_arm`` and, when rendered, the ordinary
motions ``results/scenes/{circumduction,reach,wave}``: ``armtrack render
sample_scenes/NAME/scene.yaml -o results/scenes/NAME``) the stereo clouds are computed once
(not timed), then the whole sequence is tracked under each prior
setting — ``none``, ``elbow``, ``shoulder``, ``both`` — with the same optimiser, data,
initialisation and schedule. Runs are interleaved (``--repeat`` rounds of all settings) so that a
loaded machine slows them alike; the fit rate is frames / summed per-frame fit time (point
selection, fit, clamp), taking the best round, and also in CPU seconds (``process_time``).
The prior's overhead is ``time(both) / time(none) − 1``; the per-iteration cost is reported too,
since the settings may need different numbers of iterations.

Usage::

    python benchmarks/bench_track.py [--repeat 3] [--model MODEL.json] [--out results/bench_track.json]

Without ``--model`` a joint-limit model of the default synthetic subject is fitted first (default
config, about a minute) and cached as ``results/bench_track_model.json``.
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

from armtrack.config import config_to_dict, load_config  # noqa: E402
from armtrack.fileio import atomic_write  # noqa: E402
from armtrack.tracker.fitting.arm_fit import FitConfig  # noqa: E402
from armtrack.tracker.fitting.fit_config import PRIOR_MODES  # noqa: E402
from armtrack.tracker.fitting.sequence import sequence_metrics, track_clouds  # noqa: E402

SCENES = {
    "inverted_arm": REPO / "sample_scenes" / "inverted_arm",
    **{n: REPO / "results" / "scenes" / n for n in ("circumduction", "reach", "wave")},
}
KEYS = (
    "inverted_fraction",
    "twist_error_deg_median",
    "twist_error_deg_p95",
    "twist_error_deg_median_flexed",
    "elbow_error_mm_median",
    "wrist_error_mm_median",
)


def default_model(path: Path):  # type: ignore[no-untyped-def]
    from armtrack.limits.io import read_markers_csv
    from armtrack.limits.model import JointLimitModel
    from armtrack.limits.synth import write_synthetic_subject

    if not path.is_file():
        d = write_synthetic_subject(path.parent / "bench_track_subject")
        JointLimitModel.fit_markers(read_markers_csv(d / "trials.csv").markers).save(path)
    from armtrack.tracker.stages import load_limits_model

    return load_limits_model(path)


def scene_clouds(root: Path) -> tuple[list[tuple[int, np.ndarray]], object, np.ndarray]:
    from armtrack.tracker.sensing.pointcloud import frame_point_cloud
    from armtrack.tracker.synthetic.scene_dir import SceneDir

    sd = SceneDir(root)
    rig = sd.rig()
    truth = sd.read_truth()
    frames = sd.frames(rig.names[0])
    clouds = [(f, frame_point_cloud(sd.read_images(f), rig).points) for f in frames]
    return clouds, truth, np.stack([c.center_mm for c in rig.cameras])


def run_once(clouds, truth, viewpoints, model, prior: str) -> tuple[dict, float, float, int]:  # type: ignore[no-untyped-def]
    from armtrack.tracker.fitting.body import ArmBody

    cfg = load_config(FitConfig, {"prior": prior})
    c0 = time.process_time()
    poses = track_clouds(
        clouds,
        ArmBody(),
        lambda f: truth.T_world_thorax[truth.index(f)],
        cfg,
        model,
        viewpoints_mm=viewpoints,
        truth_init=(truth.shoulder_q[0], float(truth.elbow_flexion_deg[0])),
    )
    cpu = time.process_time() - c0
    wall = sum(p.fit_time_s for p in poses)
    iters = sum(p.iterations for p in poses)
    m = sequence_metrics(poses, truth)
    m.pop("per_frame", None)
    return m, wall, cpu, iters


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=REPO / "results" / "bench_track.json")
    ap.add_argument("--scene", choices=sorted(SCENES), action="append", help="Only these scenes.")
    args = ap.parse_args()
    model = (
        default_model(REPO / "results" / "bench_track_model.json")
        if args.model is None
        else default_model(args.model)
    )
    import torch

    doc: dict = {
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
        },
        "repeat": args.repeat,
        "fit_config": config_to_dict(FitConfig()),
        "scenes": {},
    }
    for name, root in SCENES.items():
        if args.scene and name not in args.scene:
            continue
        if not (root / "calibration.yaml").is_file():
            print(f"{name}: not rendered ({root}), skipped")
            continue
        clouds, truth, vp = scene_clouds(root)
        best: dict[str, dict] = {}
        for _ in range(args.repeat):
            for prior in PRIOR_MODES:
                m, wall, cpu, iters = run_once(clouds, truth, vp, model, prior)
                row = best.get(prior)
                if row is None or wall < row["fit_time_s"]:
                    best[prior] = {
                        **{k: m[k] for k in KEYS},
                        "frames": m["frames"],
                        "fit_time_s": wall,
                        "cpu_time_s": cpu,
                        "fit_fps": m["frames"] / wall,
                        "iterations": iters,
                        "ms_per_iteration": 1000 * wall / max(iters, 1),
                        "status_counts": m["status_counts"],
                    }
        base, full = best["none"], best["both"]
        summary = {
            "prior_overhead_time": full["fit_time_s"] / base["fit_time_s"] - 1.0,
            "prior_overhead_per_iteration": full["ms_per_iteration"] / base["ms_per_iteration"]
            - 1.0,
        }
        doc["scenes"][name] = {"runs": best, **summary}
        print(f"\n{name} ({len(clouds)} frames, best of {args.repeat})")
        head = f"{'prior':9s} {'inv%':>5s} {'twist°':>7s} {'tw°≥30':>7s} {'elbow':>6s} {'wrist':>6s} {'fps':>6s} {'ms/it':>6s} {'iters':>6s}"
        print(head)
        for prior in PRIOR_MODES:
            r = best[prior]
            print(
                f"{prior:9s} {100 * r['inverted_fraction']:5.0f} {r['twist_error_deg_median']:7.1f} "
                f"{r['twist_error_deg_median_flexed']:7.1f} {r['elbow_error_mm_median']:6.1f} "
                f"{r['wrist_error_mm_median']:6.1f} {r['fit_fps']:6.1f} {r['ms_per_iteration']:6.1f} "
                f"{r['iterations']:6d}"
            )
        print(
            f"prior overhead: {100 * summary['prior_overhead_time']:+.0f}% fit time, "
            f"{100 * summary['prior_overhead_per_iteration']:+.0f}% per iteration"
        )
    with atomic_write(args.out) as f:
        json.dump(doc, f, indent=1, default=float)
        f.write("\n")
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
