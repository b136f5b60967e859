"""Scene stages: render a scene file into a folder; stereo clouds of a rendered folder."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from armtrack.errors import InputError
from armtrack.tracker.stages._folders import check_image_sizes, scene_rig, select_frames

__all__ = ["CloudsRun", "compute_clouds", "render_scene_file"]

log = logging.getLogger(__name__)


def render_scene_file(
    scene_file: str | Path | Any,
    out_dir: str | Path | None = None,
    *,
    frames: str | Sequence[int] | None = None,
    overrides: Sequence[str] = (),
    overwrite: bool = False,
    depth: bool = True,
    on_frame: Callable[[int], Any] | None = None,
) -> tuple[Any, Path, Any]:
    """Render a scene file (or a loaded :class:`armtrack.tracker.synthetic.scene.Scene` or
    :class:`armtrack.tracker.synthetic.upper_scene.UpperScene`; a file with ``kind: upper_body``
    is an upper-body scene) into a scene folder (default ``results/scenes/<name>``).

    Returns:
        ``(scene, out_dir, RenderResult)`` (:func:`armtrack.tracker.synthetic.scene.render_scene`).

    Raises:
        InputError: a bad scene file, override or frame range, or a folder of another scene.
    """
    from armtrack.tracker.synthetic.frame_range import parse_frame_range
    from armtrack.tracker.synthetic.scene import load_scene, render_scene
    from armtrack.tracker.synthetic.upper_scene import (
        UpperScene,
        is_upper_scene_file,
        load_upper_scene,
        render_upper_scene,
    )

    from_file = isinstance(scene_file, str | Path)
    upper = is_upper_scene_file(scene_file) if from_file else isinstance(scene_file, UpperScene)
    if from_file:
        load = load_upper_scene if upper else load_scene
        scene = load(scene_file, list(overrides), strict=True)
    else:
        scene = scene_file
    render_scene = render_upper_scene if upper else render_scene  # upper bodies: kind upper_body
    cfg = scene.config
    out = Path(out_dir) if out_dir is not None else Path("results") / "scenes" / cfg.name
    if frames is None or isinstance(frames, str):
        try:
            frames = parse_frame_range(frames, cfg.n_frames)
        except ValueError as err:
            raise InputError(f"frames: {err}") from None
    try:
        result = render_scene(
            scene,
            out,
            frames,
            overwrite=overwrite,
            depth=depth,
            keep_scene_file=Path(scene_file) if from_file else None,
            on_frame=on_frame,
        )
    except InputError:
        raise
    except ValueError as err:
        raise InputError(str(err)) from None
    return scene, out, result


@dataclass(frozen=True)
class CloudsRun:
    """What :func:`compute_clouds` did (frames written, skipped, failed with their message)."""

    out_dir: Path
    written: list[int]
    skipped: list[int]
    failed: dict[str, str]
    n_points: list[int]
    stereo_s: list[float]
    """Seconds of :func:`frame_point_cloud` per written frame."""
    total_s: float
    quality_path: Path | None
    overall: dict[str, float] | None
    """Depth error overall (``quality.json``), ``None`` when no frame was scored."""


def _overall(per_frame: Mapping[str, Mapping[str, Any]]) -> dict[str, float]:
    rows = [
        q
        for q in per_frame.values()
        if q.get("n_pixels", 0) > 0 and not math.isnan(q.get("median_mm", math.nan))
    ]
    n_scored = sum(int(q.get("n_pixels", 0)) for q in per_frame.values())
    n_matched = sum(int(q.get("n_matched", 0)) for q in per_frame.values())
    if not rows:
        return {"median_mm": math.nan, "p90_mm": math.nan, "completeness": math.nan, "frames": 0}
    w = [q["n_matched"] for q in rows]
    return {
        "median_mm": sum(q["median_mm"] * wi for q, wi in zip(rows, w, strict=True))
        / max(sum(w), 1),
        "p90_mm": sum(q["p90_mm"] * wi for q, wi in zip(rows, w, strict=True)) / max(sum(w), 1),
        "completeness": n_matched / n_scored if n_scored else math.nan,
        "frames": len(rows),
    }


def _frame_quality(sd: Any, f: int, cloud: Any) -> dict[str, Any] | None:
    """Depth error of one frame's pairs on arm pixels (``None`` without depth and labels)."""
    from armtrack.tracker.sensing.stereo import depth_errors, summarize_errors
    from armtrack.tracker.synthetic.scene_dir import SceneDirError

    lefts = [r.calib.left.name for r in cloud.pairs]
    if not all(sd.depth_path(c, f).is_file() and sd.label_path(c, f).is_file() for c in lefts):
        return None
    try:
        depth, labels = sd.read_depth(f, lefts), sd.read_labels(f, lefts)
    except SceneDirError as err:
        log.warning("frame %d: no quality (%s)", f, err)
        return None
    pairs_q, errs, n_scored = {}, [], 0
    for r in cloud.pairs:
        name = r.calib.left.name
        e, n = depth_errors(r.disparity, r.calib, depth[name], labels[name])
        pairs_q[r.calib.name] = summarize_errors(e, n)
        errs.append(e)
        n_scored += n
    pooled = np.concatenate(errs) if errs else np.zeros(0)
    q = summarize_errors(pooled, n_scored)
    return {**q, "n_matched": len(pooled), "n_points": len(cloud.points), "pairs": pairs_q}


def compute_clouds(
    scene_dir: str | Path,
    out_dir: str | Path | None = None,
    cfg: Any | None = None,
    *,
    frames: str | Sequence[int] | None = None,
    overwrite: bool = False,
    keep_going: bool = True,
    quality: bool = True,
    on_frame: Callable[[int], Any] | None = None,
) -> CloudsRun:
    """Stereo point clouds of a rendered scene folder: ``OUT/<frame:06d>.ply`` (world mm).

    Frames whose PLY exists are skipped unless ``overwrite``. With ``keep_going`` a frame that
    fails is recorded and the others go on, else the first failure raises. With ``quality`` the
    resolved config goes to ``OUT/stereo_config.yaml`` and the depth errors on arm pixels (when
    the scene has depth and labels) to ``OUT/quality.json``, written last and only when some
    cloud exists: a run where every frame failed leaves nothing.

    Args:
        scene_dir: the scene folder; out_dir: default ``DIR/clouds``; cfg: a StereoConfig.
        frames: ``"A:B"``, a list, or ``None`` (every frame with images).

    Raises:
        InputError: no calibration or stereo pairs, no images, images whose size is not the
            calibration's, frames that select nothing.
    """
    import json

    from armtrack.config import save_config
    from armtrack.fileio import atomic_write
    from armtrack.tracker.sensing.pointcloud import frame_point_cloud, write_ply
    from armtrack.tracker.sensing.stereo import StereoConfig, StereoError, rig_pairs
    from armtrack.tracker.synthetic.scene_dir import SceneDir, SceneDirError

    cfg = StereoConfig() if cfg is None else cfg
    sd = SceneDir(scene_dir)
    rig, available, cams = scene_rig(sd)
    if not rig.pairs:
        raise InputError(
            f"{sd.calibration_yaml}: the calibration defines no stereo pairs ('pairs')"
        )
    if frames is not None and not isinstance(frames, str):
        missing = sorted(set(frames) - set(available))
        if missing:
            raise InputError(f"{sd.root}: no images for frame(s) {missing[:5]}; render them first")
    todo_all = select_frames(frames, available)
    if not todo_all:
        raise InputError(f"{sd.root}: frames {frames!r} select no frame with images")
    check_image_sizes(sd, rig, todo_all[0], cams)
    rig_pairs(rig, cfg)  # a pair that cannot be matched (StereoError) fails before any work
    out = Path(out_dir) if out_dir is not None else sd.root / "clouds"
    quality_path = out / "quality.json"
    old: dict[str, Any] = {}
    if quality and quality_path.is_file():
        try:
            old = json.loads(quality_path.read_text(encoding="utf-8")).get("frames", {})
        except (OSError, ValueError):
            log.warning("ignoring unreadable %s", quality_path)
    todo = [f for f in todo_all if overwrite or not (out / f"{f:06d}.ply").is_file()]
    skipped = [f for f in todo_all if f not in set(todo)]
    per_frame = {k: v for k, v in old.items() if int(k) in set(skipped)}
    failed: dict[str, str] = {}
    written, n_points, seconds = [], [], []
    t_start = time.perf_counter()
    for f in todo:
        try:
            images = sd.read_images(f, cams)
            t0 = time.perf_counter()
            cloud = frame_point_cloud(images, rig, cfg)
        except (SceneDirError, StereoError, ValueError) as err:
            if not keep_going:
                raise InputError(f"frame {f}: {err}") from None
            failed[str(f)] = str(err)
            log.warning("frame %d failed: %s", f, err)
            continue
        seconds.append(time.perf_counter() - t0)
        n_points.append(len(cloud.points))
        write_ply(cloud, str(out / f"{f:06d}.ply"))
        written.append(f)
        if quality:
            q = _frame_quality(sd, f, cloud)
            if q is not None:
                per_frame[str(f)] = q
        if on_frame is not None:
            on_frame(f)
    total_s = time.perf_counter() - t_start
    has_clouds = bool(written) or any(out.glob("*.ply"))
    overall = _overall(per_frame) if per_frame else None
    wrote_quality = None
    if quality and has_clouds:
        save_config(cfg, out / "stereo_config.yaml")
        if per_frame or failed:
            doc = {
                "units": "mm",
                "method": "per pair: |f B / d - true rectified depth| on arm pixels (part ids 2, "
                "3, 4) of the left rectified view",
                "overall": _overall(per_frame),
                "frames": {k: per_frame[k] for k in sorted(per_frame, key=int)},
                "failed": failed,
            }
            with atomic_write(quality_path) as fh:
                json.dump(doc, fh, indent=1, default=float)
                fh.write("\n")
            wrote_quality = quality_path
    return CloudsRun(
        out, written, skipped, failed, n_points, seconds, total_s, wrote_quality, overall
    )
