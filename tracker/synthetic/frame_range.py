"""Frame ranges of scenes as users write them (``--frames A:B``, experiment ``frames:``).

Standard library only, so experiment planning and the CLI can parse ranges without importing
OpenCV or torch.
"""

from __future__ import annotations

__all__ = ["parse_frame_range"]


def parse_frame_range(spec: str | None, n_frames: int, *, clip: bool = False) -> range:
    """``"A:B"`` (either end optional, B exclusive) or ``"A"`` → frames of an ``n_frames`` scene.

    A range that ends past the scene is refused, unless ``clip`` (then it is cut at the end: an
    experiment-wide range applied to scenes of several lengths).

    Raises:
        ValueError: not of that form, negative, ending past the scene (without ``clip``), or
            selecting no frame.

    Example:
        >>> parse_frame_range("2:5", 10), parse_frame_range(":3", 10), parse_frame_range("4", 10)
        (range(2, 5), range(0, 3), range(4, 5))
        >>> parse_frame_range("5:99", 10, clip=True)
        range(5, 10)
    """
    if spec is None:
        return range(n_frames)
    parts = str(spec).split(":")
    try:
        if len(parts) == 1:
            a = int(parts[0])
            b = a + 1
        elif len(parts) == 2:
            a = int(parts[0]) if parts[0].strip() else 0
            b = int(parts[1]) if parts[1].strip() else n_frames
        else:
            raise ValueError
    except ValueError:
        raise ValueError(
            f"expected A:B (e.g. 0:10, 5:, :3) or one frame index, got {spec!r}"
        ) from None
    if a < 0 or b < 0:
        raise ValueError(f"frame indices must be ≥ 0, got {spec!r}")
    if b > n_frames and not clip and a < n_frames:
        raise ValueError(
            f"{spec!r} ends past the scene, which has {n_frames} frame(s) (0…{n_frames - 1}); "
            f"use {a}:{n_frames} (or {a}:) instead"
        )
    r = range(a, min(b, n_frames))
    if len(r) == 0:
        raise ValueError(f"{spec!r} selects no frame (the scene has frames 0…{n_frames - 1})")
    return r
