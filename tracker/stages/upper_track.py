"""The upper-body tracking stage: a scene folder's images and calibration → poses, sizes, metrics.

:func:`track_upper_scene` runs, for the frames asked:

1. **clouds**: stereo on every pair whose two images exist for the frame (a camera missing in
   some frames is tracked without; a frame with no complete pair is ``no_data``), then the
   background removed (:func:`armtrack.tracker.sensing.segment.remove_background`); the body
   clouds are cached as ``OUT/clouds/<frame:06d>.ply`` and read back on a re-run;
2. **sizes**: :func:`armtrack.tracker.fitting.upper_calibrate.calibrate_sizes` on the first
   frames (or the sizes given, or a batch's shared sizes);
3. **tracking**: :func:`armtrack.tracker.fitting.upper_track.track_upper_clouds`, while a
   worker process makes the later frames' clouds on a second core
   (:class:`armtrack.tracker.stages.body_clouds.CloudPipeline`, ``cloud_workers``);
4. **scoring** (only now, and only when the folder has ``truth.json``):
   :func:`armtrack.tracker.fitting.upper_metrics.upper_body_metrics`.

Nothing before step 4 opens ``truth.json``: the same folder with the file removed gives the
same poses. Outputs (written into a partial folder that replaces ``OUT`` only when the whole run
succeeded): ``poses.json``, ``sizes.json``, ``metrics.json`` (with truth),
``track_config.yaml`` and, with ``figures``, ``overlay.png``.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic.dataclasses import dataclass as pydantic_dataclass

from armtrack.config import STRICT
from armtrack.errors import InputError
from armtrack.tracker.fitting.upper_calibrate import CalibrationConfig
from armtrack.tracker.fitting.upper_track import UpperTrackConfig
from armtrack.tracker.sensing.segment import SegmentConfig
from armtrack.tracker.sensing.stereo_config import StereoConfig
from armtrack.tracker.stages._folders import check_image_sizes, scene_rig, select_frames, staged
from armtrack.tracker.stages.body_clouds import CloudPipeline, body_clouds, write_points
from armtrack.tracker.stages.upper_priors import run_prior, shared_sizes

__all__ = [
    "UPPER_POSES_FORMAT",
    "UpperRunConfig",
    "UpperTrackRun",
    "body_clouds",
    "compare_upper_with_without_limits",
    "estimate_track",
    "load_upper_run_config",
    "track_upper_scene",
    "truth_track",
]

log = logging.getLogger(__name__)

UPPER_POSES_FORMAT = "armtrack-upper-body-poses"


@pydantic_dataclass(config=STRICT)
class UpperRunConfig:
    """An upper-body tracking run (``configs/track/upper.yaml``)."""

    track: UpperTrackConfig = dataclasses.field(default_factory=UpperTrackConfig)
    """Per-frame fit, search, lost detection."""
    calibration: CalibrationConfig = dataclasses.field(default_factory=CalibrationConfig)
    """Body sizes from the first frames."""
    stereo: StereoConfig = dataclasses.field(default_factory=StereoConfig)
    """Stereo matching and cloud filtering."""
    segment: SegmentConfig = dataclasses.field(default_factory=SegmentConfig)
    """Background removal."""
    prior: Literal["given", "none", "box", "cone", "nn", "paper"] = "given"
    """The shoulder prior (with ``track.fit.use_limits``): ``given``, the joint-limit model
    passed (``--limits``); ``none``, no shoulder prior but the elbow and pronation ranges;
    ``box`` / ``cone`` / ``nn`` / ``paper``, the baselines and the seed paper's field of
    :mod:`armtrack.tracker.fitting.shoulder_prior`, fitted on the range-of-motion quaternions
    the given model was fitted on (a batch's ``limits:`` subject provides them)."""
    cache_clouds: bool = True
    """Keep the body clouds as ``OUT/clouds/*.ply`` and reuse them on a re-run."""
    cloud_workers: Literal[0, 1] = 1
    """1: a worker process makes the clouds while the tracker fits (two cores: the
    end-to-end rate); 0: in the tracker's process, one after the other (a batch, whose workers
    already fill the cores, sets 0)."""
    figures: bool = True
    """Write ``overlay.png`` (the fit over one camera's images of a few frames)."""
    figure_frames: tuple[int, ...] = ()
    """Frames of the figure; empty: four spread over the run."""


def load_upper_run_config(
    source: str | Path | None = None, overrides: Sequence[str] = ()
) -> UpperRunConfig:
    """The run config from a YAML file (default: the bundled ``configs/track/upper.yaml``) with
    ``KEY=VALUE`` overrides (``track.fit.use_limits=false``)."""
    from armtrack.config import load_config
    from armtrack.resources import config_file

    return load_config(
        UpperRunConfig,
        config_file("track/upper.yaml") if source is None else source,
        list(overrides),
    )


@dataclass(frozen=True)
class UpperTrackRun:
    """What :func:`track_upper_scene` produced (``poses``: one
    :class:`armtrack.tracker.fitting.upper_track.UpperFramePose` per frame)."""

    poses: list[Any]
    calibration: Any | None
    sizes: Any
    metrics: dict[str, Any] | None
    out_dir: Path
    timings_s: dict[str, float]


def truth_track(sd: Any, frames: Sequence[int]) -> tuple[Any, dict[str, float] | None]:
    """The truth of ``frames`` as an :class:`armtrack.tracker.fitting.upper_metrics.UpperBodyTrack`
    (NaN rows where a frame has none) and the rendered body's measures (``None`` when the truth
    does not state the body). For scoring only."""
    from armtrack.tracker.fitting.upper_metrics import UpperBodyTrack

    tr = sd.read_truth()
    if tr.left is None:
        raise InputError(
            f"{sd.truth_json}: not an upper-body truth (no left arm); track it with the "
            "single-arm tracker (armtrack track --body arm)"
        )
    n = len(frames)
    J = np.full((n, 6, 3), np.nan)
    T = np.full((n, 4, 4), np.nan)
    Q = np.full((n, 2, 4), np.nan)
    E = np.full((n, 2), np.nan)
    P = np.full((n, 2), np.nan)
    L = tr.left
    for k, f in enumerate(frames):
        try:
            i = tr.index(f)
        except KeyError:
            continue
        J[k] = [
            tr.shoulder_mm[i],
            tr.elbow_mm[i],
            tr.wrist_mm[i],
            L["shoulder_mm"][i],
            L["elbow_mm"][i],
            L["wrist_mm"][i],
        ]
        T[k] = tr.T_world_thorax[i]
        Q[k] = [tr.shoulder_q[i], L["shoulder_q"][i]]
        E[k] = np.deg2rad([tr.elbow_flexion_deg[i], L["elbow_flexion_deg"][i]])
        P[k] = np.deg2rad([tr.pronation_deg[i], L["pronation_deg"][i]])
    measures = None
    body = tr.meta.get("body")
    if isinstance(body, dict):
        try:
            sh = body["shoulder_offset_mm"]
            hand = body["hand"]
            measures = {
                "upper_arm_length_mm": float(body["upper_arm"]["length_mm"]),
                "forearm_length_mm": float(body["forearm"]["length_mm"]),
                "hand_length_mm": float(hand["offset_mm"]) + float(hand["semi_axes_mm"][0]),
                "hand_width_mm": 2.0 * float(hand["semi_axes_mm"][2]),
                "shoulder_breadth_mm": 2.0 * abs(float(sh[2])),
            }
        except (KeyError, TypeError, IndexError, ValueError):
            measures = None
    return UpperBodyTrack(
        joints_mm=J, T_world_thorax=T, shoulder_q=Q, elbow_rad=E, pronation_rad=P
    ), measures


def estimate_track(poses: Sequence[Any]) -> Any:
    """The tracked frames (:class:`armtrack.tracker.fitting.upper_track.UpperFramePose`, in
    order) as an :class:`armtrack.tracker.fitting.upper_metrics.UpperBodyTrack`, for scoring."""
    import torch

    from armtrack.limits.rotations import axis_angle_to_quaternion, quaternion_to_matrix
    from armtrack.tracker.fitting.upper_metrics import UpperBodyTrack

    rv = torch.tensor([p.thorax_rotvec_rad for p in poses], dtype=torch.float64).reshape(-1, 3)
    q = axis_angle_to_quaternion(rv)
    T = np.tile(np.eye(4), (len(poses), 1, 1))
    T[:, :3, :3] = quaternion_to_matrix(q).numpy()
    T[:, :3, 3] = np.array([p.thorax_translation_mm for p in poses], dtype=np.float64).reshape(
        -1, 3
    )
    return UpperBodyTrack(
        joints_mm=np.array([p.joints_mm for p in poses], dtype=np.float64).reshape(-1, 6, 3),
        T_world_thorax=T,
        shoulder_q=np.array([p.shoulder_quaternion_wxyz for p in poses], dtype=np.float64).reshape(
            -1, 2, 4
        ),
        elbow_rad=np.deg2rad(
            np.array([p.elbow_flexion_deg for p in poses], dtype=np.float64).reshape(-1, 2)
        ),
        pronation_rad=np.deg2rad(
            np.array([p.pronation_deg for p in poses], dtype=np.float64).reshape(-1, 2)
        ),
    )


def track_upper_scene(
    scene_dir: str | Path,
    out_dir: str | Path,
    cfg: UpperRunConfig | None = None,
    limits: Any | None = None,
    *,
    frames: str | Sequence[int] | None = None,
    clouds_dir: str | Path | None = None,
    sizes: Any | None = None,
    limits_path: str | None = None,
    on_frame: Callable[[Any], None] | None = None,
    prior_quaternions: Any | None = None,
    sizes_cache: str | Path | None = None,
) -> UpperTrackRun:
    """Track the upper body in a scene folder (module docstring).

    Args:
        cfg: the run's settings (default :func:`load_upper_run_config`).
        limits: the right-shoulder joint-limit model (serves both arms); required with
            ``cfg.track.fit.use_limits``.
        frames: ``"A:B"``, a list, or ``None`` (every frame with images).
        clouds_dir: a folder of body clouds ``<frame:06d>.ply`` to read instead of stereo.
        sizes: body sizes to use instead of calibrating (an :class:`UpperBodySizes`).
        limits_path: recorded in ``poses.json``.
        on_frame: called with each tracked frame's pose (progress bars).
        prior_quaternions: ``(n, 4)`` the range-of-motion quaternions of ``limits`` (right-arm
            convention), needed by the baseline priors of ``cfg.prior``.
        sizes_cache: a JSON file shared by the runs of one scene (a batch): the first run
            calibrates (with ``limits``, priors on, whatever its own setting) and writes it, the
            others read it, so settings differ only in the per-frame prior.

    Raises:
        InputError: no calibration or images, images of the wrong size, a limits model of the
            wrong joint or side, no frames, a missing cloud, a baseline prior without
            ``prior_quaternions``.
    """
    import torch

    from armtrack.config import config_to_dict, save_config
    from armtrack.fileio import write_json
    from armtrack.tracker.fitting.upper_body import anthropometric_prior, sizes_from_tensor
    from armtrack.tracker.fitting.upper_calibrate import calibrate_sizes
    from armtrack.tracker.fitting.upper_metrics import upper_body_metrics
    from armtrack.tracker.fitting.upper_track import track_upper_clouds
    from armtrack.tracker.stages.models import check_limits_model
    from armtrack.tracker.synthetic.scene_dir import SceneDir

    cfg = load_upper_run_config() if cfg is None else cfg
    use_limits = cfg.track.fit.use_limits
    if use_limits and limits is None and cfg.prior != "none":
        raise InputError(
            "the upper-body fit with limits needs a right-shoulder model: pass --limits "
            "MODEL.json (armtrack limits fit) or --no-limits"
        )
    if limits is not None:
        # a right-shoulder model in the ISB thorax frame; it serves both arms (the left arm is
        # mirrored into the right-arm convention)
        check_limits_model(limits, limits_path or "the limits model")
    run_cfg, prior = run_prior(cfg, limits, prior_quaternions)
    sd = SceneDir(scene_dir)
    rig, available, cams = scene_rig(sd)
    todo = select_frames(frames, available)
    if not todo:
        raise InputError(f"{sd.root}: no frames to track (images under images/{rig.names[0]}/)")
    present = [c for c in cams if sd.image_path(c, todo[0]).is_file()]
    check_image_sizes(sd, rig, todo[0], present)  # a camera may miss some frames
    if clouds_dir is not None:
        missing = [f for f in todo if not (Path(clouds_dir) / f"{f:06d}.ply").is_file()]
        if missing:
            raise InputError(
                f"{Path(clouds_dir) / f'{missing[0]:06d}.ply'}: cloud not found "
                f"({len(missing)} frame(s) missing)"
            )
    viewpoints = np.stack([c.center_mm for c in rig.cameras])
    final = Path(out_dir)
    timings: dict[str, float] = {}
    with staged(final) as out:
        cache = Path(clouds_dir) if clouds_dir is not None else None
        if cache is None and cfg.cache_clouds and (final / "clouds").is_dir():
            cache = final / "clouds"
        write_dir = None
        if cfg.cache_clouds and clouds_dir is None:
            write_dir = out / "clouds"
            write_dir.mkdir(parents=True, exist_ok=True)
        # clouds for the calibration first, then the rest made by a worker process while the
        # tracker fits: the end-to-end rate counts the first ones' time in full
        pipe = CloudPipeline(sd, rig, cfg, cache, write_dir, workers=cfg.cloud_workers)
        try:
            t0 = time.perf_counter()
            calibrating = cfg.calibration.enabled and sizes is None
            n_first = cfg.calibration.frames * cfg.calibration.stride if calibrating else 0
            pipe.start(todo[:n_first], here=True)  # while the worker starts
            clouds = pipe.take(n_first)
            timings["calibration_clouds_s"] = time.perf_counter() - t0
            calib = None
            t1 = time.perf_counter()
            if sizes is not None:
                body_sizes = sizes
            elif cfg.calibration.enabled and sizes_cache is not None:
                body_sizes, calib = shared_sizes(Path(sizes_cache), clouds, cfg, limits, viewpoints)
            elif cfg.calibration.enabled:
                calib = calibrate_sizes(
                    clouds, cfg.track, cfg.calibration, limits, viewpoints_mm=viewpoints
                )
                body_sizes = calib.sizes
            else:
                prior = anthropometric_prior(cfg.calibration.stature_mm)
                body_sizes = sizes_from_tensor(torch.as_tensor(prior.mean))
            timings["calibration_s"] = time.perf_counter() - t1
            t1 = time.perf_counter()
            pipe.start(todo[n_first:])
            tracked_clouds: list[tuple[int, np.ndarray]] = []

            def feed() -> Any:
                for item in itertools.chain(clouds, pipe):  # lazily: each as it comes
                    tracked_clouds.append(item)
                    yield item

            poses = track_upper_clouds(
                feed(), body_sizes, run_cfg.track, prior, viewpoints_mm=viewpoints,
                on_frame=on_frame,
            )  # fmt: skip
            timings["track_s"] = time.perf_counter() - t1  # the other clouds made alongside
        finally:
            pipe.close()
        timings.update(pipe.secs)
        clouds = tracked_clouds
        if write_dir is not None and cache is not None and cache != write_dir:
            for f, pts in clouds:  # cached frames are carried into the new folder
                if not (write_dir / f"{f:06d}.ply").is_file():
                    write_points(write_dir / f"{f:06d}.ply", pts)
        n = max(len(poses), 1)
        timings["fit_fps"] = n / max(sum(p.fit_time_s for p in poses), 1e-9)
        # frame-sets per second of wall time, calibration left out: the calibration frames'
        # clouds in full, then the tracking phase (the other clouds made alongside the fit)
        wall = timings["calibration_clouds_s"] + timings["track_s"]
        timings["end_to_end_fps"] = n / max(wall, 1e-9)
        metrics = None
        if sd.truth_json.is_file():  # scoring only: nothing above has read the truth
            truth, measures = truth_track(sd, [p.frame for p in poses])
            metrics = upper_body_metrics(
                estimate_track(poses),
                truth,
                status=[p.status for p in poses],
                est_sizes=body_sizes,
                true_sizes=measures,
            )
            metrics["use_limits"] = use_limits
            metrics["prior"] = cfg.prior if use_limits else "off"
            metrics["timings"] = dict(timings)
        save_config(cfg, out / "track_config.yaml")
        write_json(
            out / "sizes.json",
            {
                "sizes": config_to_dict(body_sizes),
                "calibration": None if calib is None else calib.to_dict(),
            },
        )
        write_json(
            out / "poses.json",
            {
                "format": UPPER_POSES_FORMAT,
                "version": 1,
                "units": {"length": "mm", "angle": "deg", "rotvec": "rad", "time": "s"},
                "conventions": {
                    "quaternion": "(w, x, y, z); each shoulder in the ISB thorax frame, right "
                    "then left, the left in the right-arm convention (mirrored across the "
                    "thorax's sagittal plane)",
                    "thorax": "T_world_thorax from thorax_rotvec_rad and thorax_translation_mm "
                    "(IJ); axes X forward, Y up, Z right",
                    "positions": "world frame of the scene's calibration, mm",
                },
                "scene": str(sd.root),
                "limits_model": limits_path,
                "use_limits": use_limits,
                "prior": cfg.prior if use_limits else "off",
                "sizes": config_to_dict(body_sizes),
                "timings_s": timings,
                "frames": [p.to_dict() for p in poses],
            },
        )
        if metrics is not None:
            write_json(out / "metrics.json", metrics)
        if cfg.figures and poses:
            from armtrack.tracker.fitting.upper_figures import overlay_figure

            overlay_figure(
                out / "overlay.png", sd, rig, [("fit", poses, body_sizes)], cfg.figure_frames
            )
    return UpperTrackRun(poses, calib, body_sizes, metrics, final, timings)


def compare_upper_with_without_limits(
    scene_dir: str | Path,
    out_dir: str | Path,
    limits: Any,
    cfg: UpperRunConfig | None = None,
    *,
    frames: str | Sequence[int] | None = None,
    limits_path: str | None = None,
    on_frame: Callable[[Any], None] | None = None,
) -> dict[str, Any]:
    """Track one scene with the priors on and off, nothing else changed: the body clouds are
    computed once (``OUT/clouds``) and read by both runs; each run calibrates its own sizes.
    Writes ``OUT/with_limits/``, ``OUT/without_limits/`` (:func:`track_upper_scene` folders),
    ``OUT/metrics.json`` (both runs' metrics, with truth) and ``OUT/comparison.png``.

    Returns:
        ``{"with_limits": UpperTrackRun, "without_limits": UpperTrackRun, "metrics", "figures",
        "clouds_timings_s"}`` (the shared clouds' ``stereo_s`` and ``segment_s``: the runs'
        own timings hold none, since they read the clouds).
    """
    from armtrack.config import config_to_dict, load_config
    from armtrack.fileio import write_json
    from armtrack.tracker.synthetic.scene_dir import SceneDir

    cfg = load_upper_run_config() if cfg is None else cfg
    d = config_to_dict(cfg)
    d["track"]["fit"]["use_limits"] = True
    on = load_config(UpperRunConfig, d)
    d["track"]["fit"]["use_limits"] = False
    off = load_config(UpperRunConfig, d)
    sd = SceneDir(scene_dir)
    rig, available, _ = scene_rig(sd)
    todo = select_frames(frames, available)
    final = Path(out_dir)
    with staged(final) as out:
        cdir = out / "clouds"
        cdir.mkdir(parents=True, exist_ok=True)
        old = final / "clouds" if (final / "clouds").is_dir() else None
        _, cloud_secs = body_clouds(sd, rig, todo, on, cache_dir=old, write_dir=cdir)
        runs = {}
        for key, c in (("with_limits", on), ("without_limits", off)):
            c = dataclasses.replace(c, figures=False)
            runs[key] = track_upper_scene(
                scene_dir,
                out / key,
                c,
                limits,
                frames=todo,
                clouds_dir=cdir,
                limits_path=limits_path,
                on_frame=on_frame,
            )
        metrics = None
        if runs["with_limits"].metrics is not None:
            metrics = {k: r.metrics for k, r in runs.items()}
            write_json(out / "metrics.json", metrics)
        figures = []
        if cfg.figures:
            from armtrack.tracker.fitting.upper_figures import overlay_figure

            overlay_figure(
                out / "comparison.png",
                sd,
                rig,
                [
                    ("with limits", runs["with_limits"].poses, runs["with_limits"].sizes),
                    ("without limits", runs["without_limits"].poses, runs["without_limits"].sizes),
                ],
                cfg.figure_frames,
            )
            figures.append(final / "comparison.png")
    return {
        "with_limits": dataclasses.replace(runs["with_limits"], out_dir=final / "with_limits"),
        "without_limits": dataclasses.replace(
            runs["without_limits"], out_dir=final / "without_limits"
        ),
        "metrics": metrics,
        "figures": figures,
        "clouds_timings_s": cloud_secs,
    }
