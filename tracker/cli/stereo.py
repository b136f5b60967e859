"""``armtrack stereo``: a rendered scene folder → one fused, filtered world point cloud per frame.

Reads ``DIR/calibration.yaml`` and ``DIR/images/<camera>/<frame>.png`` (the layout of
:mod:`armtrack.tracker.synthetic.scene_dir`), runs :func:`armtrack.tracker.sensing.pointcloud.frame_point_cloud` on every frame and
writes ``CLOUDS/<frame:06d>.ply`` (binary PLY through open3d, positions in world mm, normals,
colours; written to a temporary file and renamed). Frames whose PLY exists are skipped unless
``--overwrite``. A frame whose images are missing or unreadable is **recorded as failed and the
run goes on**; the failures are listed at the end, in ``quality.json``, and the exit status is 1.
The resolved stereo config is saved as ``CLOUDS/stereo_config.yaml``; it and ``quality.json`` are
written last, and only when some cloud exists (a run where every frame failed leaves nothing).
The work is :func:`armtrack.tracker.stages.compute_clouds`.

When the scene has depth and label PNGs, ``CLOUDS/quality.json`` holds per frame and pair the
depth error on arm pixels (median, p90, completeness; :func:`armtrack.tracker.sensing.stereo.depth_quality`: the
pair's disparity map against the rendered depth in the left rectified view), and overall figures:
the pixel-weighted mean of the per-frame medians and p90s, and the pooled completeness.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from armtrack.cli_support import ThreadsOption

__all__ = ["register", "stereo"]

DEFAULT_SCENE_DIR = "sample_scenes/inverted_arm"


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
    threads: ThreadsOption = None,
) -> None:
    """Stereo point clouds (world mm) for every frame of a rendered scene folder."""
    from armtrack.cli_support import apply_threads, stderr, user_errors
    from armtrack.config import load_config
    from armtrack.resources import default_path

    root = scene_dir if scene_dir is not None else default_path(DEFAULT_SCENE_DIR)
    with user_errors():
        from tqdm import tqdm

        from armtrack.tracker.sensing.stereo import StereoConfig
        from armtrack.tracker.stages import compute_clouds

        cfg = load_config(StereoConfig, config, list(set_ or []))
        apply_threads(threads, opencv=True)
        with tqdm(desc=f"stereo {root.name}", unit="frame", disable=None) as bar:
            run = compute_clouds(
                root, out, cfg, frames=frames, overwrite=overwrite, on_frame=lambda _: bar.update()
            )
    n = len(run.written)
    mean = sum(run.n_points) / n if n else 0
    rate = f", {n / sum(run.stereo_s):.1f} frames/s" if n and sum(run.stereo_s) > 0 else ""
    typer.echo(
        f"{run.out_dir}: {n} cloud(s) written (mean {mean:.0f} points{rate}), "
        f"{len(run.skipped)} skipped (already done), {len(run.failed)} failed"
    )
    o = run.overall
    if o is not None and run.quality_path is not None:
        typer.echo(
            f"depth error on arm pixels: median {o['median_mm']:.1f} mm, p90 {o['p90_mm']:.1f} mm, "
            f"completeness {100 * o['completeness']:.0f}% ({run.quality_path.name})"
        )
    if run.failed:
        err = stderr()
        for k, msg in run.failed.items():
            err.print(f"failed frame {k}: {msg}", markup=False)
        if not run.written and run.quality_path is None:
            err.print(f"nothing written to {run.out_dir}", markup=False)
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add ``armtrack stereo`` to the app."""
    app.command("stereo")(stereo)
