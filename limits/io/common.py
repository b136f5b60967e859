"""What every marker reader shares: the error type, the result records, length units.

The readers (:mod:`~armtrack.limits.io.csv_markers`, :mod:`~armtrack.limits.io.c3d`,
:mod:`~armtrack.limits.io.trc`, :mod:`~armtrack.limits.io.bvh`) and the marker-set mapping
(:mod:`~armtrack.limits.io.markerset`) import this module and nothing of each other, so the
package has no import cycle: ``common`` ← readers, ``markerset`` ← ``bvh`` ← :mod:`~armtrack.limits.io.read`.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from armtrack.errors import InputError

__all__ = [
    "HUMAN_UPPER_ARM_MM",
    "OUR_MARKERS",
    "UNIT_TO_MM",
    "LabelledPoints",
    "MarkerData",
    "MarkerFileError",
    "unit_scale_to_mm",
    "warn_if_not_human_sized",
]

#: Our marker names: required for fitting first, then the optional ones.
OUR_MARKERS = ("shoulder", "elbow", "wrist", "neck", "IJ", "PX", "C7", "T8")

#: Length units the readers understand, as millimetres per unit.
UNIT_TO_MM = {"mm": 1.0, "cm": 10.0, "dm": 100.0, "m": 1000.0, "in": 25.4, "inch": 25.4}

#: A median upper arm (shoulder to elbow marker, mm) outside this range is not human-sized:
#: the file's length unit was probably read wrongly.
HUMAN_UPPER_ARM_MM = (150.0, 500.0)


class MarkerFileError(InputError):
    """A marker file that cannot be read; the message names the file, where, and the fix."""


@dataclass(frozen=True)
class LabelledPoints:
    """Raw trajectories as a file holds them, before a marker set names them.

    Attributes:
        labels: the file's labels, one per point (prefixes kept).
        points: ``(frames, len(labels), 3)`` float64 in millimetres, NaN = missing.
        frame_numbers: ``(frames,)`` int64.
        rate_hz: sampling rate, or ``None`` when unknown.
        source: the file path.
        source_units: the unit the file was written in.
    """

    labels: list[str]
    points: np.ndarray
    frame_numbers: np.ndarray
    rate_hz: float | None
    source: str
    source_units: str


@dataclass(frozen=True)
class MarkerData:
    """Marker trajectories read from a file, under our marker names.

    Attributes:
        markers: our name → ``(frames, 3)`` float64 positions in millimetres, NaN = missing.
        frame_numbers: ``(frames,)`` int64 frame numbers as in the file.
        rate_hz: the sampling rate, or ``None`` when the file does not say (CSV).
        source: the file path.
        labels: for each of our names, the file labels it came from (two or more: the midpoint).
        units: always ``"mm"`` after reading.
        source_units: the unit the file was written in.
    """

    markers: dict[str, np.ndarray]
    frame_numbers: np.ndarray
    rate_hz: float | None
    source: str
    labels: dict[str, list[str]] = field(default_factory=dict)
    units: str = "mm"
    source_units: str = "mm"

    @property
    def n_frames(self) -> int:
        """The number of frames."""
        return len(self.frame_numbers)

    def summary(self) -> dict[str, object]:
        """A JSON-friendly summary: frames, rate, units and, per marker, how many frames miss it."""
        return {
            "source": self.source,
            "frames": self.n_frames,
            "rate_hz": self.rate_hz,
            "source_units": self.source_units,
            "markers": {
                k: {
                    "labels": self.labels.get(k, [k]),
                    "missing_frames": int((~np.isfinite(v).all(-1)).sum()),
                }
                for k, v in self.markers.items()
            },
        }


def unit_scale_to_mm(units: str, where: str) -> float:
    """Millimetres per ``units`` (``"mm"``, ``"cm"``, ``"m"``, ``"in"``…), or a clear error.

    ``where`` names what gave the unit (a header field, or the ``--units`` option).

    Example:
        >>> unit_scale_to_mm("Metres", "units"), unit_scale_to_mm("in", "units")
        (1000.0, 25.4)
    """
    key = str(units).strip().lower()
    if key in ("millimeters", "millimetres"):
        key = "mm"
    if key in ("meters", "metres"):
        key = "m"
    if key not in UNIT_TO_MM:
        raise MarkerFileError(
            f"{where}: unknown length unit {units!r}; expected one of {', '.join(UNIT_TO_MM)}"
        )
    return UNIT_TO_MM[key]


def warn_if_not_human_sized(
    markers: Mapping[str, np.ndarray],
    *,
    source: str,
    units: str,
    scale: float,
    choices: Mapping[str, float],
    logger: logging.Logger,
) -> None:
    """Log a warning when the median upper arm (``shoulder`` to ``elbow``, mm) is not human-sized.

    Args:
        markers: our names → ``(frames, 3)`` positions in mm, read with ``units``.
        source: the file, for the message.
        units: the unit the file was read in; ``scale`` its millimetres per unit.
        choices: the units this format accepts (name → mm per unit); the warning names the one
            that would make the arm closest to 300 mm, as the ``--units`` value to pass.
        logger: the reader's logger (the warning is attributed to it).
    """
    if "shoulder" not in markers or "elbow" not in markers:
        return
    lengths = np.linalg.norm(markers["elbow"] - markers["shoulder"], axis=-1)
    lengths = lengths[np.isfinite(lengths)]
    if lengths.size == 0:
        return
    upper = float(np.median(lengths))
    lo, hi = HUMAN_UPPER_ARM_MM
    if lo <= upper <= hi:
        return
    guess = {u: upper / scale * s for u, s in choices.items()}
    likely = min(guess, key=lambda u: abs(np.log(max(guess[u], 1e-9) / 300.0)))
    if lo <= guess[likely] <= hi:
        logger.warning(
            "%s: upper arm is %.3g mm with units=%r, not human-sized; the file is probably in "
            "%r: pass --units %s",
            source,
            upper,
            units,
            likely,
            likely,
        )
    else:
        logger.warning(
            "%s: upper arm is %.3g mm with units=%r, not human-sized; check the file's length "
            "unit (--units: %s) and the marker set",
            source,
            upper,
            units,
            ", ".join(choices),
        )
