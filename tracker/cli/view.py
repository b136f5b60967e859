"""``armtrack overlay`` and ``armtrack view``: look at tracked upper-body runs.

    armtrack overlay RUN/ [RUN2/ ...] -o fit.mp4 [--camera NAME] [--fps HZ] [--scale S]
    armtrack view RUN/ [RUN2/ ...] -o run.rrd [--fps HZ] [--png]

Each RUN is a folder of ``armtrack track --body upper``. ``overlay`` draws the fitted body over
one camera's images, one panel per run side by side
(:func:`armtrack.tracker.viewers.write_overlay`); ``view`` writes a rerun recording of the
cameras, images, clouds, fitted bodies and truth (:func:`armtrack.tracker.viewers.write_recording`),
opened with ``rerun run.rrd``. The scene folder is the one poses.json records (``--scene`` to
give another); ``--label`` names the panels (default: the folders' names).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

__all__ = ["overlay", "register", "view"]

_RUNS = typer.Argument(metavar="RUN/...", help="Run folders of armtrack track --body upper.")
_SCENE = typer.Option("--scene", help="Scene folder (default: the one poses.json records).")
_LABEL = typer.Option("--label", help="A run's name in captions, once per run, in order.")
_FPS = typer.Option("--fps", help="Frame rate, Hz (default: the scene's truth.json, else 30).")


def _read(runs: list[Path], labels: list[str] | None, scene: Path | None) -> list[Any]:
    from armtrack.errors import InputError
    from armtrack.tracker.viewers import read_run

    if labels and len(labels) != len(runs):
        raise InputError(f"--label: give one per run ({len(runs)}), got {len(labels)}")
    names = labels or [None] * len(runs)
    return [read_run(r, label=n, scene_dir=scene) for r, n in zip(runs, names, strict=True)]


def overlay(
    runs: Annotated[list[Path], _RUNS],
    out: Annotated[Path, typer.Option("--out", "-o", help="Video to write (.mp4).")],
    camera: Annotated[
        str | None, typer.Option("--camera", help="Camera drawn (default: the rig's first).")
    ] = None,
    fps: Annotated[float | None, _FPS] = None,
    scale: Annotated[
        float, typer.Option("--scale", help="Panel size relative to the camera image.")
    ] = 0.5,
    scene: Annotated[Path | None, _SCENE] = None,
    label: Annotated[list[str] | None, _LABEL] = None,
) -> None:
    """Draw the fitted upper body over a camera's images, runs side by side, as an MP4 video."""
    from armtrack.cli_support import user_errors

    with user_errors():
        from armtrack.tracker.viewers import write_overlay

        read = _read(runs, label, scene)
        path = write_overlay(read, out, camera=camera, fps=fps, scale=scale)
    typer.echo(f"wrote {path}: {len(read)} panel(s)")


def view(
    runs: Annotated[list[Path], _RUNS],
    out: Annotated[Path, typer.Option("--out", "-o", help="Recording to write (.rrd).")],
    fps: Annotated[float | None, _FPS] = None,
    png: Annotated[
        bool, typer.Option("--png", help="Keep the images as PNG (default: JPEG, smaller).")
    ] = False,
    scene: Annotated[Path | None, _SCENE] = None,
    label: Annotated[list[str] | None, _LABEL] = None,
) -> None:
    """Write a rerun recording (cameras, images, clouds, fitted bodies, truth) to open with rerun."""
    from armtrack.cli_support import user_errors

    with user_errors():
        from armtrack.tracker.viewers import write_recording

        read = _read(runs, label, scene)
        path = write_recording(read, out, fps=fps, jpeg_quality=None if png else 85)
    typer.echo(f"wrote {path}: {len(read)} run(s); open it with: rerun {path}")


def register(app: typer.Typer) -> None:
    """Add ``armtrack overlay`` and ``armtrack view`` to the app."""
    app.command("overlay")(overlay)
    app.command("view")(view)
