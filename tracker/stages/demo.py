"""The demo chain (``armtrack demo``): synthetic subject → model → eval → picture, then the
bundled inverted-arm scene tracked with and without the model, then the upper-body inverted arm
rendered and tracked from its images alone with and without the model."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from armtrack.tracker.stages.models import load_limits_model, track_config
from armtrack.tracker.stages.track import compare_with_without_limits

__all__ = [
    "QUICK_FIT",
    "QUICK_SUBJECT",
    "TRACK_FIGURE_FRAMES",
    "TRACK_SCENE",
    "UPPER_FIGURE_FRAMES",
    "UPPER_SCENE",
    "run_limits_demo",
    "run_track_demo",
    "run_upper_demo",
]

log = logging.getLogger(__name__)

#: ``armtrack demo --quick``: subject sizes and fit overrides (seconds instead of a minute).
QUICK_SUBJECT = {
    "n_frames": 4000,
    "n_uniform": 5000,
    "n_band": 2000,
    "n_inverted": 1000,
    "n_valid": 2000,
}
QUICK_FIT = {"guided": {"steps": 60, "refine_rounds": 0, "grid": 48}}
#: Planes of elevation (degrees) drawn in ``limits_field.png``.
#: The demo's tracking scene (bundled, pre-rendered) and the frames of its comparison figure.
TRACK_SCENE = "sample_scenes/inverted_arm"
TRACK_FIGURE_FRAMES = (0, 13, 26, 39)
#: The upper-body demo's scene file (rendered on demand) and its comparison figure's frames.
UPPER_SCENE = "sample_scenes/upper_inverted_arm/scene.yaml"
UPPER_FIGURE_FRAMES = (0, 20, 32, 39)


@contextlib.contextmanager
def _no_status(_: str) -> Iterator[None]:
    yield


def run_limits_demo(
    out_dir: str | Path,
    *,
    quick: bool = False,
    seed: int = 0,
    status: Callable[[str], Any] | None = None,
) -> dict[str, Any]:
    """Synthetic subject → fit → eval → picture, written under ``out_dir``: ``subject/``,
    ``shoulder_model.json``, ``limits_config.yaml``, ``limits_eval.json`` / ``.md`` and
    ``limits_field.png``.

    Args:
        quick: a small subject and a short fit (for tests); seed: seeds the subject.
        status: optional ``status(message)`` context-manager factory shown around each step.

    Returns:
        ``{"out_dir", "subject_dir", "model_path", "config_path", "eval_json", "eval_md",
        "field_png", "rows", "fit_report", "seconds": {step: s}}`` (paths as :class:`Path`).
    """
    from armtrack.config import load_config, save_config
    from armtrack.fileio import atomic_write, write_json
    from armtrack.limits import workflows as wf
    from armtrack.limits.evaluate import format_table
    from armtrack.limits.figures import plot_limits_field
    from armtrack.limits.model import LimitsConfig
    from armtrack.limits.synth import write_synthetic_subject

    st = status or _no_status
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}

    t0 = time.perf_counter()
    subject_dir = out / "subject"
    with st("writing the synthetic subject…"):
        write_synthetic_subject(subject_dir, seed=seed, **(QUICK_SUBJECT if quick else {}))
    seconds["synth"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    cfg = load_config(LimitsConfig, QUICK_FIT if quick else None)
    with st(f"fitting the joint-limit model ({cfg.method})…"):
        model = wf.fit_files([subject_dir / "trials.csv"], config=cfg)
    model_path = out / "shoulder_model.json"
    model.save(model_path)
    config_path = out / "limits_config.yaml"
    save_config(cfg, config_path)
    seconds["fit"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    with st("evaluating against the truth and 3 baselines…"):
        result = wf.evaluate_model(model, subject_dir)
    result["model"]["path"] = str(model_path)
    eval_json = out / "limits_eval.json"
    write_json(eval_json, result)
    eval_md = out / "limits_eval.md"
    with atomic_write(eval_md) as f:
        f.write(
            f"# Joint limits: model vs baselines on the synthetic subject (seed {seed}"
            f"{', quick' if quick else ''})\n\n{format_table(result['rows'])}\n"
        )
    seconds["eval"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    field_png = out / "limits_field.png"
    with st("drawing the valid set…"):
        plot_limits_field(model, subject_dir, field_png)
    seconds["plot"] = time.perf_counter() - t0
    return {
        "out_dir": out,
        "subject_dir": subject_dir,
        "model_path": model_path,
        "config_path": config_path,
        "eval_json": eval_json,
        "eval_md": eval_md,
        "field_png": field_png,
        "rows": result["rows"],
        "fit_report": model.fit_report,
        "seconds": seconds,
    }


def run_track_demo(
    out_dir: str | Path,
    model_path: str | Path,
    *,
    quick: bool = False,
    status: Callable[[str], Any] | None = None,
) -> dict[str, Any]:
    """Track the bundled inverted-arm scene with and without the model
    (:func:`compare_with_without_limits`, the bundled ``configs/track/default.yaml``) into
    ``DIR/track/``; write ``DIR/metrics.json`` and ``DIR/track_config.yaml``. ``quick`` tracks
    the first 8 frames only.

    Returns:
        ``{"metrics", "runs": {scene: comparison dict}, "figures": [paths], "seconds"}``.
    """
    from armtrack.config import save_config
    from armtrack.fileio import write_json
    from armtrack.resources import config_file, default_path

    st = status or _no_status
    out = Path(out_dir)
    model = load_limits_model(model_path)
    cfg = track_config(config_file("track/default.yaml"))
    save_config(cfg, out / "track_config.yaml")
    seconds: dict[str, float] = {}
    runs: dict[str, dict[str, Any]] = {}
    t0 = time.perf_counter()
    with st("tracking the inverted-arm scene with and without limits…"):
        runs["inverted_arm"] = compare_with_without_limits(
            default_path(TRACK_SCENE),
            out / "track",
            model,
            cfg,
            frames=range(8) if quick else None,
            figure_frames=() if quick else TRACK_FIGURE_FRAMES,
            limits_path=str(model_path),
        )
    seconds["track"] = time.perf_counter() - t0
    metrics: dict[str, Any] = dict(runs["inverted_arm"]["metrics"] or {})
    write_json(out / "metrics.json", metrics)
    figures = [p for r in runs.values() for p in r["figures"]]
    return {"metrics": metrics, "runs": runs, "figures": figures, "seconds": seconds}


def run_upper_demo(
    out_dir: str | Path,
    model_path: str | Path,
    *,
    quick: bool = False,
    status: Callable[[str], Any] | None = None,
) -> dict[str, Any]:
    """Render the upper-body inverted arm into ``DIR/scenes/upper_inverted_arm`` (skipped when
    that folder already holds this scene's frames) and track it from its images with and without the model
    (:func:`armtrack.tracker.stages.upper_track.compare_upper_with_without_limits`, the bundled
    ``configs/track/upper.yaml``) into ``DIR/upper_track/``. ``quick`` renders and tracks the
    first 3 frames with a short 2-frame calibration and a smaller search.

    Then the overlay video and the rerun recording of both runs
    (:func:`armtrack.tracker.viewers.write_viewers`: ``DIR/inverted_arm.mp4``, ``.rrd``).

    Returns:
        ``{"metrics": {"with_limits", "without_limits"}, "run": comparison dict, "seconds",
        "viewers": the files written}``.
    """
    from armtrack.resources import default_path
    from armtrack.tracker.stages.scenes import render_scene_file
    from armtrack.tracker.stages.upper_track import (
        compare_upper_with_without_limits,
        load_upper_run_config,
    )
    from armtrack.tracker.synthetic.scene_dir import SceneDir
    from armtrack.tracker.synthetic.upper_scene import load_upper_scene

    st = status or _no_status
    out = Path(out_dir)
    model = load_limits_model(model_path)
    frames = range(3) if quick else None
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    scene_out = out / "scenes" / "upper_inverted_arm"
    scene = load_upper_scene(default_path(UPPER_SCENE))
    wanted = list(scene.frames if frames is None else frames)
    sd = SceneDir(scene_out)
    have = set(sd.frames()) if sd.calibration_yaml.is_file() else set()
    if sd.truth_fingerprint() != scene.fingerprint() or not set(wanted) <= have:
        with st("rendering the upper-body inverted arm…"):
            render_scene_file(scene, scene_out, frames=wanted, depth=False, overwrite=True)
    seconds["render"] = time.perf_counter() - t0
    overrides = (
        [
            "calibration.frames=2",
            "calibration.stride=1",
            "calibration.lbfgs_iter=20",
            "track.search_keep=2",
        ]
        if quick
        else []
    )
    cfg = load_upper_run_config(None, overrides)
    if not quick:
        cfg = dataclasses.replace(cfg, figure_frames=UPPER_FIGURE_FRAMES)
    t0 = time.perf_counter()
    with st("tracking the upper body from its images, with and without limits…"):
        run = compare_upper_with_without_limits(
            scene_out,
            out / "upper_track",
            model,
            cfg,
            frames=None if frames is None else list(frames),
            limits_path=str(model_path),
        )
    seconds["upper_track"] = time.perf_counter() - t0
    from armtrack.tracker.viewers import write_viewers

    t0 = time.perf_counter()
    with st("writing the inverted arm's overlay video and rerun recording…"):
        viewers = write_viewers(run["with_limits"].out_dir, run["without_limits"].out_dir, out)
    seconds["viewers"] = time.perf_counter() - t0
    return {"metrics": run["metrics"] or {}, "run": run, "seconds": seconds, "viewers": viewers}
