"""``armtrack calib``: import and export calibrations of anipose and EasyMocap.

``armtrack calib import FILE(S) -o calibration.yaml`` reads an anipose ``calib.toml``, EasyMocap's
``intri.yml`` + ``extri.yml`` (or their folder) or an armtrack ``calibration.yaml`` and writes the
armtrack calibration (OpenCV YAML, mm) of a scene folder. ``armtrack calib export CALIB --to
anipose|easymocap -o OUT`` writes the other way. The work is in
:mod:`armtrack.tracker.sensing.calib_formats`.
"""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

__all__ = ["export", "import_", "register"]

UnitsOption = Annotated[
    str | None,
    typer.Option(
        "--units",
        help="Unit of the file's translations: mm, cm or m (default: mm for anipose, m for EasyMocap).",
    ),
]


class Format(StrEnum):
    """Formats ``calib export`` writes."""

    anipose = "anipose"
    easymocap = "easymocap"


def _size(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    from armtrack.errors import InputError

    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise InputError(
            f"--size: expected WIDTHxHEIGHT in pixels, e.g. 1920x1080, got {text!r}"
        ) from None
    return w, h


def import_(
    files: Annotated[
        list[Path],
        typer.Argument(
            help="calib.toml, or intri.yml and extri.yml (or their folder), or calibration.yaml."
        ),
    ],
    out: Annotated[
        Path, typer.Option("--out", "-o", help="The armtrack calibration.yaml to write.")
    ],
    units: UnitsOption = None,
    pairs: Annotated[
        str | None,
        typer.Option(
            "--pairs",
            help="Stereo pairs by index (0-1,2-3) or name (a:b); 'none' for none "
            "(default: 0-1,2-3,… in file order, each ordered left/right by position).",
        ),
    ] = None,
    size: Annotated[
        str | None,
        typer.Option("--size", help="Image size WxH for EasyMocap cameras without H_/W_ keys."),
    ] = None,
) -> None:
    """Read another tool's calibration into an armtrack calibration.yaml (world mm)."""
    from armtrack.cli_support import user_errors

    with user_errors():
        from armtrack.tracker.sensing.calib_formats import parse_pairs, read_any
        from armtrack.tracker.sensing.cameras import write_calibration

        rig = read_any(
            files,
            units=units,
            pairs=None if pairs is None else parse_pairs(pairs),
            image_size=_size(size),
        )
        write_calibration(rig, out)
    shown = ", ".join(f"{a}-{b}" for a, b in rig.pairs) or "none"
    typer.echo(f"{out}: {len(rig)} camera(s) {', '.join(rig.names)}; stereo pairs {shown}")


def export(
    calibration: Annotated[
        list[Path],
        typer.Argument(help="The calibration to convert (any format `calib import` reads)."),
    ],
    to: Annotated[Format, typer.Option("--to", help="Format to write.")],
    out: Annotated[
        Path,
        typer.Option(
            "--out", "-o", help="Folder to write into (anipose: also a path ending in .toml)."
        ),
    ],
    units: UnitsOption = None,
) -> None:
    """Write a calibration as anipose calib.toml or EasyMocap intri.yml + extri.yml."""
    from armtrack.cli_support import user_errors

    with user_errors():
        from armtrack.tracker.sensing.calib_formats import read_any, write_anipose, write_easymocap

        rig = read_any(calibration)
        if to is Format.anipose:
            path = out if out.suffix == ".toml" else out / "calib.toml"
            path.parent.mkdir(parents=True, exist_ok=True)
            write_anipose(rig, path, units=units or "mm")
            written = [path]
        else:
            written = list(write_easymocap(rig, out, units=units or "m"))
    typer.echo(f"wrote {', '.join(map(str, written))} ({len(rig)} camera(s); pairs are not stored)")


def register(app: typer.Typer) -> None:
    """Add ``armtrack calib import|export`` to the app."""
    sub = typer.Typer(
        help="Import and export anipose / EasyMocap calibrations.", no_args_is_help=True
    )
    sub.command("import")(import_)
    sub.command("export")(export)
    app.add_typer(sub, name="calib")
