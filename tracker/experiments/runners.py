"""What each kind of batch task does: fit the limits, render a scene, compute its clouds, track.

Each runner takes the task's JSON-able ``spec``, the (partial) folder to write into and the RUNS
folder (relative paths in a spec are taken from it), and returns the ``info`` of the task's
``result.json``. The scheduling, retries and publishing are :mod:`armtrack.tracker.experiments.batch`'s.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

__all__ = ["RUNNERS"]


def _run_limits(spec: Mapping[str, Any], out: Path, runs: Path) -> dict[str, Any]:
    from armtrack.config import load_config, save_config
    from armtrack.limits.model import LimitsConfig
    from armtrack.limits.synth import SubjectROM, write_synthetic_subject
    from armtrack.limits.workflows import fit_files

    rom = load_config(SubjectROM, spec["subject"])
    cfg = load_config(LimitsConfig, spec["config"])
    subject = write_synthetic_subject(
        out / "subject",
        rom,
        seed=int(spec["seed"]),
        n_frames=int(spec["n_frames"]),
        noise_mm=float(spec["noise_mm"]),
        n_uniform=1000,
        n_band=100,
        n_inverted=50,
        n_valid=100,
    )
    t0 = time.perf_counter()
    model = fit_files([subject / "trials.csv"], config=cfg)
    model.save(out / "model.json")
    save_config(cfg, out / "limits_config.yaml")
    return {"fit_s": time.perf_counter() - t0, "primitives": int(model.blobs.n_primitives)}


def _run_render(spec: Mapping[str, Any], out: Path, runs: Path) -> dict[str, Any]:
    from armtrack.tracker.stages import render_scene_file
    from armtrack.tracker.synthetic.scene import scene_from_mapping

    upper = spec["scene"].get("kind") == "upper_body"
    if upper:
        from armtrack.tracker.synthetic.upper_scene import upper_scene_from_mapping

        scene = upper_scene_from_mapping(spec["scene"])
    else:
        scene = scene_from_mapping(spec["scene"])
    t0 = time.perf_counter()
    # an upper-body render replaces its whole folder: render beside the task's log, move in
    target = out / ".render" if upper else out
    _, _, result = render_scene_file(
        scene, target, frames=spec["frames"], depth=bool(spec.get("depth", False))
    )
    if upper:
        for p in target.iterdir():
            p.rename(out / p.name)
        target.rmdir()
    return {"render_s": time.perf_counter() - t0, "render_frames": len(result.rendered)}


def _in_runs(path: str, runs: Path) -> Path:
    p = Path(path)
    return p if p.is_absolute() else runs / p


def _run_clouds(spec: Mapping[str, Any], out: Path, runs: Path) -> dict[str, Any]:
    import numpy as np

    if spec.get("body") == "upper":
        return _run_body_clouds(spec, out, runs)

    from armtrack.config import load_config
    from armtrack.tracker.sensing.stereo import StereoConfig
    from armtrack.tracker.stages import compute_clouds

    cfg = load_config(StereoConfig, spec["stereo"])
    run = compute_clouds(
        _in_runs(spec["scene_dir"], runs),
        out,
        cfg,
        frames=spec["frames"],
        overwrite=True,
        keep_going=False,
        quality=False,
    )
    return {
        "stereo_s": run.total_s,
        "stereo_frames": len(run.written),
        "points_median": float(np.median(run.n_points)) if run.n_points else 0.0,
    }


def _run_body_clouds(spec: Mapping[str, Any], out: Path, runs: Path) -> dict[str, Any]:
    """Background-removed body clouds of an upper-body experiment's scene."""
    import numpy as np

    from armtrack.config import load_config
    from armtrack.tracker.sensing.segment import SegmentConfig
    from armtrack.tracker.sensing.stereo import StereoConfig
    from armtrack.tracker.stages.upper_track import UpperRunConfig, body_clouds
    from armtrack.tracker.synthetic.scene_dir import SceneDir

    cfg = UpperRunConfig(
        stereo=load_config(StereoConfig, spec["stereo"]["stereo"]),
        segment=load_config(SegmentConfig, spec["stereo"]["segment"]),
    )
    sd = SceneDir(_in_runs(spec["scene_dir"], runs))
    out.mkdir(parents=True, exist_ok=True)
    clouds, secs = body_clouds(sd, sd.rig(), spec["frames"], cfg, write_dir=out)
    n = [len(p) for _, p in clouds]
    return {
        "stereo_s": secs["stereo_s"] + secs["segment_s"],
        "stereo_frames": len(clouds),
        "points_median": float(np.median(n)) if n else 0.0,
    }


def _run_track(spec: Mapping[str, Any], out: Path, runs: Path) -> dict[str, Any]:
    """One (scene, setting) run: the single arm's :func:`track_scene`, or the upper body's
    :func:`track_upper_scene` for ``body: upper`` (its info adds the calibration's seconds)."""
    from armtrack.config import load_config
    from armtrack.tracker.stages import load_limits_model, track_config, track_scene
    from armtrack.tracker.stages.upper_track import UpperRunConfig, track_upper_scene

    upper = spec.get("body") == "upper"
    cfg = load_config(UpperRunConfig, spec["track"]) if upper else track_config(spec["track"])
    if upper:  # the batch's workers fill the cores already: no cloud worker of its own
        cfg = dataclasses.replace(cfg, cloud_workers=0)
    model_path = spec.get("limits_model")
    model = None if model_path is None else load_limits_model(_in_runs(model_path, runs))
    kw: dict[str, Any] = {}
    if upper:
        kw["sizes_cache"] = _sizes_cache(spec, cfg, runs)
        if cfg.prior not in ("given", "none") and model is not None:
            from armtrack.limits.workflows import trial_quaternions

            # the baselines are fitted on the ROM trials the experiment's model was fitted on
            subject = _in_runs(model_path, runs).parent / "subject"  # type: ignore[arg-type]
            kw["prior_quaternions"] = trial_quaternions(model, subject)[0]
    run = (track_upper_scene if upper else track_scene)(
        _in_runs(spec["scene_dir"], runs),
        out,
        cfg,
        model,
        frames=spec["frames"],
        clouds_dir=_in_runs(spec["clouds_dir"], runs),
        limits_path=model_path,
        **kw,
    )
    info = {
        "fit_s": sum(p.fit_time_s for p in run.poses),
        "fit_frames": len(run.poses),
        "has_truth": run.metrics is not None,
    }
    if upper:
        info["calibration_s"] = run.timings_s.get("calibration_s")
    return info


def _sizes_cache(spec: Mapping[str, Any], cfg: Any, runs: Path) -> Path:
    """Where the runs of one scene (its clouds) share their calibrated body sizes:
    ``RUNS/calibrations/<clouds folder>-<hash of the frames, model and settings>.json``."""
    import hashlib
    import json

    from armtrack.config import config_to_dict
    from armtrack.tracker.stages.upper_priors import calibration_config

    # every setting that shapes the calibration; the per-frame priors' switches do not
    with_model = spec.get("limits_model") is not None
    track = config_to_dict(calibration_config(cfg, with_model).track)
    calib = config_to_dict(cfg.calibration)
    doc = json.dumps(
        [spec["clouds_dir"], spec.get("limits_model"), spec["frames"], track, calib],
        sort_keys=True,
    )
    tag = hashlib.sha256(doc.encode()).hexdigest()[:10]
    return runs / "calibrations" / f"{Path(spec['clouds_dir']).name}-{tag}.json"


#: What each task kind runs: ``runner(spec, out folder, RUNS folder) -> info``.
RUNNERS: dict[str, Callable[[Mapping[str, Any], Path, Path], dict[str, Any]]] = {
    "limits": _run_limits,
    "render": _run_render,
    "clouds": _run_clouds,
    "track": _run_track,
}
