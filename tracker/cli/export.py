"""``armtrack export``: a tracked upper-body sequence as BVH, TRC, C3D or OpenSim MOT.

    armtrack export POSES.json --to bvh|trc|c3d|mot [-o OUT] [--fps HZ] [--up z|y] [--units mm|m]

Reads the ``poses.json`` of ``armtrack track --body upper`` and writes ``OUT`` (default
``poses.<ext>`` beside it; a folder gets ``poses.<ext>`` inside, created if needed). The frame
rate is ``--fps``, else the scene folder's ``truth.json`` ``fps``, else 30. The work is
:func:`armtrack.tracker.exports.export_poses`, whose modules state each format's conventions.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

__all__ = ["export", "register"]


def export(
    poses: Annotated[
        Path,
        typer.Argument(
            metavar="POSES.json", help="poses.json of armtrack track --body upper (or its folder)."
        ),
    ],
    to: Annotated[str, typer.Option("--to", help="Format to write: bvh, trc, c3d or mot.")],
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="File or folder to write (default: beside POSES)."),
    ] = None,
    fps: Annotated[
        float | None,
        typer.Option("--fps", help="Frame rate, Hz (default: the scene's truth.json, else 30)."),
    ] = None,
    up: Annotated[
        str, typer.Option("--up", help="z: the scene's world axes; y: turned so that Y is up.")
    ] = "z",
    units: Annotated[
        str | None,
        typer.Option("--units", help="Length unit, mm or m (default: mm; m for mot)."),
    ] = None,
) -> None:
    """Export tracked upper-body poses for Blender (bvh), OpenSim / Mokka (trc, c3d, mot)."""
    from armtrack.cli_support import user_errors

    with user_errors():
        from armtrack.tracker.exports import export_poses

        res = export_poses(poses, to, out, fps=fps, up=up, units=units)
    gaps = f", {res.missing} without a pose" if res.missing else ""
    typer.echo(
        f"wrote {res.path} ({res.format}, {res.units}): {res.frames} frame(s) at {res.fps:g} fps "
        f"({res.fps_source}){gaps}"
    )


def register(app: typer.Typer) -> None:
    """Add ``armtrack export`` to the app."""
    app.command("export")(export)
