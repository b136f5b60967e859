"""Tracking stages: one scene folder tracked; one scene tracked with and without the priors."""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from armtrack.errors import InputError
from armtrack.tracker.fitting.fit_config import Prior
from armtrack.tracker.stages._folders import check_image_sizes, scene_rig, select_frames, staged
from armtrack.tracker.stages.models import check_limits_model, check_prior, track_config
from armtrack.tracker.stages.scenes import compute_clouds

__all__ = ["TrackRun", "compare_with_without_limits", "track_scene"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrackRun:
    """The outputs of :func:`track_scene`.

    Attributes:
        poses: one :class:`armtrack.tracker.fitting.sequence.FramePose` per tracked frame.
        metrics: :func:`armtrack.tracker.fitting.sequence.sequence_metrics` (``None`` without truth).
        out_dir: where the files went.
        stereo_time_s: seconds spent computing clouds (0 when all came from files).
    """

    poses: list[Any]
    metrics: dict[str, Any] | None
    out_dir: Path
    stereo_time_s: float


def _scene_body_and_torso(sd: Any, truth: Any) -> tuple[Any, np.ndarray]:
    """The body from ``scene.yaml`` (default body when absent) and a fallback torso pose."""
    from armtrack.tracker.fitting.body import ArmBody
    from armtrack.tracker.synthetic.scene import load_scene

    body = ArmBody()
    T = np.eye(4)
    if sd.scene_yaml.is_file():
        try:
            scene = load_scene(sd.scene_yaml)
            body = scene.body
            T = np.asarray(scene.T_world_thorax, dtype=np.float64)
        except Exception as err:  # a scene file we cannot resolve: keep the defaults, say so
            log.warning("%s: using the default body (%s)", sd.scene_yaml, err)
    if truth is not None and len(truth.frames):
        T = truth.T_world_thorax[0]
    return body, T


def track_scene(
    scene_dir: str | Path,
    out_dir: str | Path,
    cfg: Any,
    limits: Any | None = None,
    *,
    frames: str | Sequence[int] | None = None,
    clouds_dir: str | Path | None = None,
    limits_path: str | None = None,
    on_frame: Callable[[Any], None] | None = None,
) -> TrackRun:
    """Track a rendered scene folder; write ``OUT/poses.json``, ``OUT/metrics.json`` (with
    truth), the resolved ``OUT/track_config.yaml`` and the figures.

    Clouds come from ``clouds_dir`` (``<frame:06d>.ply`` of :func:`compute_clouds`) or are
    computed by stereo and cached as ``OUT/clouds/*.ply`` (``cfg.cache_clouds``). Nothing is
    written to ``OUT`` unless the whole run succeeds (module docstring).

    Args:
        cfg: a :class:`armtrack.tracker.fitting.sequence.TrackConfig`.
        limits: the joint-limit model, or ``None`` (then ``cfg.fit.prior`` is none or elbow).
        frames: ``"A:B"``, a list of frames, or ``None`` (every frame with images).
        limits_path: recorded in ``poses.json`` (provenance).
        on_frame: called with each frame's FramePose (progress bars).

    Raises:
        InputError: a model that does not fit the tracked arm, a prior without a model, no
            frames, images whose size is not the calibration's, a missing cloud.
    """
    from armtrack.config import config_to_dict, save_config
    from armtrack.fileio import write_json
    from armtrack.tracker.fitting.sequence import POSES_FORMAT, sequence_metrics, track_clouds
    from armtrack.tracker.sensing.pointcloud import frame_point_cloud, read_ply, write_ply
    from armtrack.tracker.synthetic.scene_dir import SceneDir

    if limits is not None:
        check_limits_model(limits, limits_path or "the limits model")
    check_prior(cfg.fit.prior, limits)
    sd = SceneDir(scene_dir)
    rig, available, cams = scene_rig(sd)
    todo = select_frames(frames, available)
    if not todo:
        raise InputError(f"{sd.root}: no frames to track (images under images/{rig.names[0]}/)")
    if clouds_dir is not None:
        missing = [f for f in todo if not (Path(clouds_dir) / f"{f:06d}.ply").is_file()]
        if missing:
            raise InputError(
                f"{Path(clouds_dir) / f'{missing[0]:06d}.ply'}: cloud not found ({len(missing)} "
                "frame(s) missing); run armtrack stereo first"
            )
    check_image_sizes(sd, rig, todo[0], cams)
    truth = sd.read_truth() if sd.truth_json.is_file() else None
    body, T_default = _scene_body_and_torso(sd, truth)
    viewpoints = np.stack([c.center_mm for c in rig.cameras])
    final = Path(out_dir)
    stereo_time = 0.0

    def T_of(frame: int) -> np.ndarray:
        if truth is not None:
            try:
                return truth.T_world_thorax[truth.index(frame)]
            except KeyError:
                pass
        return T_default

    truth_init = None
    if truth is not None:
        try:
            i0 = truth.index(todo[0])
            truth_init = (truth.shoulder_q[i0], float(truth.elbow_flexion_deg[i0]))
        except KeyError:
            truth_init = None
    with staged(final) as out:

        def clouds() -> Iterable[tuple[int, np.ndarray]]:
            nonlocal stereo_time
            for f in todo:
                name = f"{f:06d}.ply"
                src = None
                if clouds_dir is not None:
                    src = Path(clouds_dir) / name
                elif cfg.cache_clouds and (final / "clouds" / name).is_file():
                    src = final / "clouds" / name
                if src is not None:
                    yield f, read_ply(str(src))[0]
                    continue
                t0 = time.perf_counter()
                cloud = frame_point_cloud(sd.read_images(f, cams), rig, cfg.stereo)
                stereo_time += time.perf_counter() - t0
                if cfg.cache_clouds:
                    write_ply(cloud, str(out / "clouds" / name))
                yield f, cloud.points

        try:
            poses = track_clouds(
                clouds(),
                body,
                T_of,
                cfg.fit,
                limits,
                viewpoints_mm=viewpoints,
                truth_init=truth_init,
                on_frame=on_frame,
            )
        except ValueError as err:  # a frame's images or cloud unusable (stereo, sizes)
            raise InputError(str(err)) from None
        metrics = None
        if truth is not None:
            metrics = sequence_metrics(
                poses,
                truth,
                inverted_twist_deg=cfg.inverted_twist_deg,
                min_flexion_for_twist_deg=cfg.min_flexion_for_twist_deg,
            )
            metrics["prior"] = cfg.fit.prior
            metrics["init"] = poses[0].init if poses else None
            metrics["stereo_time_s"] = stereo_time
        save_config(cfg, out / "track_config.yaml")
        doc = {
            "format": POSES_FORMAT,
            "version": 1,
            "units": {"length": "mm", "angle": "deg", "time": "s"},
            "conventions": {
                "quaternion": "(w, x, y, z), real part first; shoulder rotation in the ISB "
                "thorax frame",
                "elbow_flexion_deg": "forearm along R (cos b, 0, -sin b); negative: bent backwards",
                "positions": "world frame of tracker.cameras, mm",
            },
            "scene": str(sd.root),
            "limits_model": limits_path,
            "prior": cfg.fit.prior,
            "config": config_to_dict(cfg),
            "frames": [p.to_dict() for p in poses],
        }
        write_json(out / "poses.json", doc)
        if metrics is not None:
            write_json(out / "metrics.json", metrics)
        if cfg.figures:
            from armtrack.tracker.fitting.figures import write_track_figures

            write_track_figures(out, sd, rig, body, poses, truth, metrics, cfg, T_default)
    return TrackRun(poses=poses, metrics=metrics, out_dir=final, stereo_time_s=stereo_time)


def _with_prior(cfg: Any, prior: str) -> Any:
    from armtrack.config import config_to_dict

    d = config_to_dict(cfg)
    d["fit"]["prior"] = prior
    return track_config(d)


def compare_with_without_limits(
    scene_dir: str | Path,
    out_dir: str | Path,
    limits: Any,
    cfg: Any | None = None,
    *,
    frames: Sequence[int] | None = None,
    figure_frames: Sequence[int] = (),
    limits_path: str | None = None,
    on_frame: Callable[[Any], None] | None = None,
) -> dict[str, Any]:
    """Track one scene twice — priors on (``cfg.fit.prior``, default both) and off — and compare.

    The two runs differ only in ``fit.prior``. With ``cache_clouds`` (the default) the clouds
    are computed once, first, into ``OUT/clouds`` and both runs read them, so that neither run's
    fit times hold stereo work. Writes ``OUT/with_limits/`` and ``OUT/without_limits/`` (each a
    :func:`track_scene` folder), ``OUT/metrics.json`` = ``{"with_limits": …, "without_limits":
    …}`` (with truth), ``OUT/comparison.png`` (both fits over one camera's images of
    ``figure_frames``) and ``OUT/errors.png`` (both runs' errors against frame).

    Returns:
        ``{"with_limits": TrackRun, "without_limits": TrackRun, "metrics": dict | None,
        "figures": [paths]}``.
    """
    from armtrack.fileio import write_json
    from armtrack.tracker.fitting.figures import _errors_figure, comparison_figure
    from armtrack.tracker.synthetic.scene_dir import SceneDir

    cfg = track_config() if cfg is None else cfg
    final = Path(out_dir)
    on = cfg if cfg.fit.prior is not Prior.NONE else _with_prior(cfg, "both")
    off = _with_prior(cfg, "none")
    check_limits_model(limits, limits_path or "the limits model")
    sd = SceneDir(scene_dir)
    with staged(final) as out:
        clouds_dir = None
        if on.cache_clouds:
            clouds_dir = out / "clouds"
            _, available, _ = scene_rig(sd)
            compute_clouds(
                scene_dir,
                clouds_dir,
                on.stereo,
                frames=select_frames(frames, available),
                overwrite=True,
                keep_going=False,
                quality=False,
            )
        runs = {}
        for key, c in (("with_limits", on), ("without_limits", off)):
            runs[key] = track_scene(
                scene_dir,
                out / key,
                c,
                limits,
                frames=frames,
                clouds_dir=clouds_dir,
                limits_path=limits_path,
                on_frame=on_frame,
            )
        run_on, run_off = runs["with_limits"], runs["without_limits"]
        metrics = None
        if run_on.metrics is not None and run_off.metrics is not None:
            metrics = {"with_limits": run_on.metrics, "without_limits": run_off.metrics}
            write_json(out / "metrics.json", metrics)
        figures: list[Path] = []
        if cfg.figures:
            truth = sd.read_truth() if sd.truth_json.is_file() else None
            body, T_default = _scene_body_and_torso(sd, truth)
            chosen = list(figure_frames)
            if not chosen:
                fr = [p.frame for p in run_on.poses]
                chosen = sorted({fr[0], fr[len(fr) // 3], fr[(2 * len(fr)) // 3], fr[-1]})
            comparison_figure(
                out / "comparison.png",
                sd,
                sd.rig(),
                body,
                run_on.poses,
                run_off.poses,
                truth,
                chosen,
                T_default=T_default,
            )
            figures.append(final / "comparison.png")
            if metrics is not None:
                _errors_figure(
                    out / "errors.png",
                    [
                        ("with limits", metrics["with_limits"], "#e8a33d"),
                        ("without limits", metrics["without_limits"], "#e0413a"),
                    ],
                )
                figures.append(final / "errors.png")
    return {
        "with_limits": dataclasses.replace(run_on, out_dir=final / "with_limits"),
        "without_limits": dataclasses.replace(run_off, out_dir=final / "without_limits"),
        "metrics": metrics,
        "figures": figures,
    }
