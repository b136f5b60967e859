"""``armtrack stereo``: a rendered scene folder → one fused, filtered world point cloud per frame.

Reads ``DIR/calibration.yaml`` and ``DIR/images/<camera>/<frame>.png`` (the layout of
:mod:`armtrack.tracker.synthetic.scene_dir`), runs :func:`armtrack.tracker.sensing.pointcloud.frame_point_cloud` on every frame and
writes ``CLOUDS/<frame:06d>.ply`` (binary PLY through open3d, positions in world mm, normals,
colours; written to a temporary file and renamed). Frames whose PLY exists are skipped unless
``--overwrite``. A frame whose images are missing or unreadable is **recorded as failed and the
run goes on**; the failures are listed at the end, in ``quality.json``, and the exit status is 1.
The resolved stereo config is saved as ``CLOUDS/stereo_config.yaml``.

When the scene has depth and label PNGs, ``CLOUDS/quality.json`` holds per frame and pair the
depth error on arm pixels (median, p90, completeness; :func:`armtrack.tracker.sensing.stereo.depth_quality`: the
pair's disparity map against the rendered depth in the left rectified view), and overall figures:
the pixel-weighted mean of the per-frame medians and p90s, and the pooled completeness.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Annotated, Any

import typer

__all__ = ["register", "stereo"]

log = logging.getLogger(__name__)

DEFAULT_SCENE_DIR = Path("sample_scenes/inverted_arm")


def _overall(per_frame: dict[str, dict[str, Any]]) -> dict[str, float]:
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


def stereo(
    scene_dir: Annotated[
        Path | None,
        typer.Argument(help="Rendered scene folder (default: sample_scenes/inverted_arm)."),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="Output folder for the clouds (default: DIR/clouds)."),
    ] = None,
    config: Annotated[
        Path | None, typer.Option("--config", help="StereoConfig YAML (unknown keys are an error).")
    ] = None,
    frames: Annotated[
        str | None, typer.Option("--frames", help="Frames A:B (B exclusive), e.g. 0:10.")
    ] = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Recompute frames already done.")
    ] = False,
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set", help="Override a config field, KEY=VALUE (repeatable), e.g. scale=1.0."
        ),
    ] = None,
) -> None:
    """Stereo point clouds (world mm) for every frame of a rendered scene folder."""
    import numpy as np
    from armtrack.tracker.cli.render import parse_frames
    from armtrack.tracker.sensing.pointcloud import frame_point_cloud, write_ply
    from armtrack.tracker.sensing.stereo import (
        StereoConfig,
        StereoError,
        depth_errors,
        summarize_errors,
    )
    from armtrack.tracker.synthetic.scene_dir import SceneDir, SceneDirError
    from tqdm import tqdm

    from armtrack.config import ConfigError, load_config, save_config
    from armtrack.fileio import atomic_write
    from armtrack.resources import default_path

    root = scene_dir if scene_dir is not None else default_path(str(DEFAULT_SCENE_DIR))
    sd = SceneDir(root)
    try:
        cfg = load_config(StereoConfig, config, list(set_ or []))
        rig = sd.rig()
    except (ConfigError, SceneDirError) as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    if not rig.pairs:
        typer.echo(
            f"error: {sd.calibration_yaml}: the calibration defines no stereo pairs ('pairs')",
            err=True,
        )
        raise typer.Exit(2)
    available = sd.frames(rig.pairs[0][0])
    if not available:
        typer.echo(
            f"error: {root}: no images found under images/{rig.pairs[0][0]}/; render the scene first",
            err=True,
        )
        raise typer.Exit(2)
    selected = parse_frames(frames, max(available) + 1)
    todo_all = [f for f in selected if f in set(available)]
    clouds = out if out is not None else root / "clouds"
    clouds.mkdir(parents=True, exist_ok=True)
    save_config(cfg, clouds / "stereo_config.yaml")
    quality_path = clouds / "quality.json"
    old: dict[str, Any] = {}
    if quality_path.is_file():
        try:
            old = json.loads(quality_path.read_text(encoding="utf-8")).get("frames", {})
        except (OSError, ValueError):
            log.warning("ignoring unreadable %s", quality_path)
    todo = [f for f in todo_all if overwrite or not (clouds / f"{f:06d}.ply").is_file()]
    skipped = len(todo_all) - len(todo)
    cams = sorted({c for pair in rig.pairs for c in pair})
    failed: dict[str, str] = {}
    per_frame: dict[str, dict[str, Any]] = {
        k: v for k, v in old.items() if int(k) in set(todo_all) and int(k) not in set(todo)
    }
    times: list[float] = []
    n_points: list[int] = []
    for f in tqdm(todo, desc=f"stereo {root.name}", unit="frame", disable=None):
        try:
            images = sd.read_images(f, cams)
        except SceneDirError as err:
            failed[str(f)] = str(err)
            log.warning("frame %d failed: %s", f, err)
            continue
        t0 = time.perf_counter()
        try:
            cloud = frame_point_cloud(images, rig, cfg)
        except (StereoError, ValueError) as err:
            failed[str(f)] = str(err)
            log.warning("frame %d failed: %s", f, err)
            continue
        times.append(time.perf_counter() - t0)
        n_points.append(len(cloud.points))
        write_ply(cloud, str(clouds / f"{f:06d}.ply"))
        lefts = [r.calib.left.name for r in cloud.pairs]
        if all(sd.depth_path(c, f).is_file() and sd.label_path(c, f).is_file() for c in lefts):
            try:
                depth = sd.read_depth(f, lefts)
                labels = sd.read_labels(f, lefts)
            except SceneDirError as err:
                log.warning("frame %d: no quality (%s)", f, err)
                continue
            pairs_q, errs, n_scored = {}, [], 0
            for r in cloud.pairs:
                e, n = depth_errors(
                    r.disparity, r.calib, depth[r.calib.left.name], labels[r.calib.left.name]
                )
                pairs_q[r.calib.name] = summarize_errors(e, n)
                errs.append(e)
                n_scored += n
            pooled = np.concatenate(errs) if errs else np.zeros(0)
            q = summarize_errors(pooled, n_scored)
            per_frame[str(f)] = {
                **q,
                "n_matched": len(pooled),
                "n_points": len(cloud.points),
                "pairs": pairs_q,
            }
    if per_frame or failed:
        doc = {
            "units": "mm",
            "method": "per pair: |f B / d - true rectified depth| on arm pixels (part ids 2, 3, 4) of the left rectified view",
            "overall": _overall(per_frame),
            "frames": {k: per_frame[k] for k in sorted(per_frame, key=int)},
            "failed": failed,
        }
        with atomic_write(quality_path) as fh:
            json.dump(doc, fh, indent=1, default=float)
            fh.write("\n")
    rate = f", {len(times) / sum(times):.1f} frames/s" if times else ""
    typer.echo(
        f"{clouds}: {len(times)} cloud(s) written (mean {np.mean(n_points) if n_points else 0:.0f} points{rate}), "
        f"{skipped} skipped (already done), {len(failed)} failed"
    )
    if per_frame:
        o = _overall(per_frame)
        typer.echo(
            f"depth error on arm pixels: median {o['median_mm']:.1f} mm, p90 {o['p90_mm']:.1f} mm, "
            f"completeness {100 * o['completeness']:.0f}% ({quality_path.name})"
        )
    if failed:
        for k, msg in failed.items():
            typer.echo(f"failed frame {k}: {msg}", err=True)
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add ``armtrack stereo`` to the app."""
    app.command("stereo")(stereo)
