"""Marker dropouts: frames where a marker is not where a body can put it (:func:`marker_quality`).

Optical systems lose markers in ways that still give numbers: a marker written as exactly
``(0, 0, 0)``, NaN, a jump to a ghost or a swapped label (a speed no arm reaches), or a segment
whose length changes (a marker slid or was re-identified). A fit that used such frames would
learn orientations the subject never had, so they are found here, counted by reason and set to
missing (NaN) before the shoulder frames are computed; the fit and eval reports show the counts.

Reasons, per marker and frame (a frame may have several; ``bad`` is their union):

* ``zero`` — all three coordinates exactly 0 (a common dropout code);
* ``nan`` — a coordinate is NaN or infinite (the file says missing);
* ``jump`` — the speed from the last accepted position exceeds ``max_speed_mm_s`` at the file's
  rate (skipped when the rate is unknown, e.g. CSV);
* ``segment`` — the shoulder–elbow or elbow–wrist distance differs from its median by more than
  ``segment_tolerance`` (a fraction of the median); the frame is bad for both markers.

Positions are ``(frames, 3)`` arrays in millimetres, as :func:`armtrack.limits.io.read_markers`
gives them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from armtrack.errors import InputError

__all__ = [
    "DEFAULT_MAX_SPEED_MM_S",
    "DEFAULT_SEGMENT_TOLERANCE",
    "QUALITY_REASONS",
    "SEGMENTS",
    "MarkerQuality",
    "marker_quality",
]

#: Reasons a marker sample is rejected, in report order.
QUALITY_REASONS = ("zero", "nan", "jump", "segment")

#: 10 m/s: above the hand and elbow speeds of range-of-motion and everyday arm movements
#: (fast reaching peaks near 2–5 m/s), below a ghost or label swap of a few cm in one frame at
#: 100–200 Hz.
DEFAULT_MAX_SPEED_MM_S = 10_000.0

#: A segment whose length moves more than 20 % from its median: skin markers on the acromion and
#: epicondyles move a few cm over a full range of motion, a swapped or slid marker moves more.
DEFAULT_SEGMENT_TOLERANCE = 0.2

#: Segments whose length is checked (marker pairs under our names).
SEGMENTS = (("shoulder", "elbow"), ("elbow", "wrist"))


@dataclass(frozen=True)
class MarkerQuality:
    """Which marker samples were rejected and why.

    Attributes:
        flags: marker → reason → ``(frames,)`` bool.
        bad: marker → ``(frames,)`` bool, the union of its reasons.
        bad_frames: ``(frames,)`` bool, a frame where any checked marker is bad.
        settings: the bounds used (for the report).
    """

    flags: dict[str, dict[str, np.ndarray]]
    bad: dict[str, np.ndarray]
    bad_frames: np.ndarray
    settings: dict[str, object] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.bad_frames.shape[0])

    def counts(self) -> dict[str, int]:
        """Frames with at least one marker rejected for each reason (reasons in report order)."""
        out = {}
        for r in QUALITY_REASONS:
            hit = np.zeros(self.n_frames, dtype=bool)
            for per in self.flags.values():
                hit |= per[r]
            out[r] = int(hit.sum())
        return out

    def report(self) -> dict[str, object]:
        """A JSON-friendly summary: frames, bad frames, per reason and per marker, the bounds."""
        return {
            "frames": self.n_frames,
            "bad_frames": int(self.bad_frames.sum()),
            "by_reason": self.counts(),
            "by_marker": {
                m: {r: int(v.sum()) for r, v in per.items() if v.any()}
                for m, per in self.flags.items()
            },
            **self.settings,
        }

    def masked(self, markers: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """``markers`` with every rejected sample set to NaN (copies; unchecked markers as given)."""
        out = {}
        for k, v in markers.items():
            a = np.array(v, dtype=np.float64, copy=True)
            if k in self.bad:
                a[self.bad[k]] = np.nan
            out[k] = a
        return out


def _jumps(x: np.ndarray, usable: np.ndarray, max_step_mm: float) -> np.ndarray:
    """Frames whose position is farther than ``max_step_mm`` × frames elapsed from the last
    accepted one (the first usable frame is accepted; a relocation that persists is accepted once
    the allowance, growing with the elapsed frames, covers it)."""
    out = np.zeros(len(x), dtype=bool)
    last = -1
    for i in np.flatnonzero(usable):
        if last < 0:
            last = i
            continue
        if float(np.linalg.norm(x[i] - x[last])) > max_step_mm * (i - last):
            out[i] = True
        else:
            last = i
    return out


def marker_quality(
    markers: Mapping[str, np.ndarray],
    rate_hz: float | None,
    *,
    names: Sequence[str] | None = None,
    max_speed_mm_s: float = DEFAULT_MAX_SPEED_MM_S,
    segment_tolerance: float = DEFAULT_SEGMENT_TOLERANCE,
) -> MarkerQuality:
    """Find dropped-out marker samples (see the module docstring for the reasons).

    Args:
        markers: our name → ``(frames, 3)`` positions in mm (NaN = missing).
        rate_hz: the file's sampling rate; ``None`` skips the speed check.
        names: markers to check (default: all given).
        max_speed_mm_s: the fastest a marker may move (mm/s); ``inf`` turns the check off.
        segment_tolerance: allowed relative change of a segment length from its median;
            ``inf`` turns the check off.

    Returns:
        :class:`MarkerQuality`.

    Raises:
        InputError: a bound is not positive, or the arrays are not ``(frames, 3)`` of one length.

    Example:
        >>> x = np.zeros((5, 3)) + [0.0, 0.0, 1000.0]
        >>> x[2] = 0.0
        >>> marker_quality({"wrist": x}, 100.0).counts()
        {'zero': 1, 'nan': 0, 'jump': 0, 'segment': 0}
    """
    if not (max_speed_mm_s > 0):
        raise InputError(f"max speed: expected a positive number of mm/s, got {max_speed_mm_s}")
    if not (segment_tolerance > 0):
        raise InputError(
            f"segment tolerance: expected a positive fraction (e.g. 0.2), got {segment_tolerance}"
        )
    if rate_hz is not None and not (math.isfinite(rate_hz) and rate_hz > 0):
        raise InputError(f"rate: expected a positive sampling rate in Hz, got {rate_hz}")
    keys = list(markers) if names is None else [k for k in names if k in markers]
    arrays = {k: np.asarray(markers[k], dtype=np.float64) for k in keys}
    n = None
    for k, a in arrays.items():
        if a.ndim != 2 or a.shape[1] != 3:
            raise InputError(f"markers[{k!r}]: expected shape (frames, 3), got {a.shape}")
        if n is not None and a.shape[0] != n:
            raise InputError(f"markers[{k!r}]: expected {n} frames like the others, got {len(a)}")
        n = a.shape[0]
    n = n or 0
    flags: dict[str, dict[str, np.ndarray]] = {}
    for k, a in arrays.items():
        nan = ~np.isfinite(a).all(axis=1)
        zero = ~nan & (a == 0.0).all(axis=1)
        jump = np.zeros(n, dtype=bool)
        if rate_hz is not None and math.isfinite(max_speed_mm_s):
            jump = _jumps(a, ~nan & ~zero, max_speed_mm_s / rate_hz)
        flags[k] = {"zero": zero, "nan": nan, "jump": jump, "segment": np.zeros(n, dtype=bool)}
    if math.isfinite(segment_tolerance):
        for a_name, b_name in SEGMENTS:
            if a_name not in flags or b_name not in flags:
                continue
            ok = ~(flags[a_name]["zero"] | flags[a_name]["nan"] | flags[a_name]["jump"])
            ok &= ~(flags[b_name]["zero"] | flags[b_name]["nan"] | flags[b_name]["jump"])
            if not ok.any():
                continue
            length = np.linalg.norm(arrays[a_name] - arrays[b_name], axis=1)
            med = float(np.median(length[ok]))
            off = ok & (np.abs(length - med) > segment_tolerance * med)
            flags[a_name]["segment"] |= off
            flags[b_name]["segment"] |= off
    bad = {k: np.logical_or.reduce(list(per.values())) for k, per in flags.items()}
    bad_frames = np.zeros(n, dtype=bool)
    for v in bad.values():
        bad_frames |= v
    settings = {
        "max_speed_mm_s": max_speed_mm_s if rate_hz is not None else None,
        "rate_hz": rate_hz,
        "segment_tolerance": segment_tolerance,
        "markers": keys,
    }
    return MarkerQuality(flags=flags, bad=bad, bad_frames=bad_frames, settings=settings)
