"""Output folders that never look complete before they are, and the scene-folder checks the
stages share."""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import uuid
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from armtrack.errors import InputError

__all__ = [
    "check_image_sizes",
    "move_into",
    "partial_beside",
    "scene_rig",
    "select_frames",
    "staged",
]

log = logging.getLogger(__name__)


def partial_beside(out: Path) -> Path:
    """A new hidden folder in the nearest existing ancestor of ``out`` (same file system)."""
    base = next(p for p in (out.parent, *out.parent.parents) if p.is_dir())
    partial = base / f".{out.name}.partial-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    partial.mkdir()
    return partial


def move_into(partial: Path, out: Path) -> None:
    """Move everything in ``partial`` into ``out`` (files replaced, others kept)."""
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        os.replace(partial, out)
        return
    for src in sorted(p for p in partial.rglob("*") if not p.is_dir()):
        dest = out / src.relative_to(partial)
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(src, dest)
    shutil.rmtree(partial, ignore_errors=True)


@contextlib.contextmanager
def staged(out: Path) -> Iterator[Path]:
    """Yield a partial folder for ``out``; on success its files move into ``out``, on any
    failure it is removed and ``out`` is left as it was."""
    partial = partial_beside(out)
    try:
        yield partial
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    move_into(partial, out)


def select_frames(spec: str | Sequence[int] | None, available: Sequence[int]) -> list[int]:
    """Frames asked for (``"A:B"``, a sequence or ``None``: all) that have images, in order."""
    from armtrack.tracker.synthetic.frame_range import parse_frame_range

    have = set(available)
    if spec is None:
        return list(available)
    if isinstance(spec, str):
        try:
            spec = parse_frame_range(spec, max(available) + 1)
        except ValueError as err:
            raise InputError(f"frames: {err}") from None
    return [f for f in spec if f in have]


def check_image_sizes(sd: Any, rig: Any, frame: int, cams: Sequence[str]) -> None:
    """One frame's images against the calibration's sizes (before anything is written)."""
    images = sd.read_images(frame, list(cams))
    for c, img in images.items():
        w, h = rig[c].image_size
        if (img.shape[1], img.shape[0]) != (w, h):
            raise InputError(
                f"{sd.image_path(c, frame)}: {img.shape[1]}x{img.shape[0]} pixels, but "
                f"{sd.calibration_yaml} gives camera {c!r} {w}x{h}; re-render the scene or use "
                "its own calibration"
            )


def scene_rig(sd: Any) -> tuple[Any, list[int], list[str]]:
    """(rig, frames with images, stereo cameras) of a scene folder, or InputError."""
    rig = sd.rig()
    available = sd.frames(rig.names[0])
    if not available:
        raise InputError(
            f"{sd.root}: no images under images/{rig.names[0]}/; render the scene first "
            "(armtrack render)"
        )
    cams = sorted({c for pair in rig.pairs for c in pair}) or list(rig.names)
    return rig, available, cams
