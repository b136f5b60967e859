"""Marker preprocessing before shoulder frames: dropouts, short-gap filling, low-pass, SCoRE centre.

What researchers do to a real session before computing joint angles, in this order
(:func:`prepare_markers`):

1. **Dropouts** (:mod:`armtrack.limits.io.quality`): zeros, NaN, far jumps and segment-length
   changes are found, counted and set to missing; they are never fitted silently.
2. **Short gaps** (``fill_gaps = N``, default 0: off): gaps of at most ``N`` frames between two
   present samples are interpolated (``"cubic"``: a cubic spline through the present samples, or
   ``"linear"``); longer gaps and gaps at either end stay missing.
3. **Low-pass** (``lowpass_hz``, default off): a zero-phase Butterworth filter
   (``scipy.signal.butter`` + ``filtfilt``: the filter runs forward and back, so the effective
   order is twice ``lowpass_order`` and there is no lag). Off by default so a fit sees the data
   as recorded and earlier fits stay the same; 6 Hz with order 2 (the 4th-order zero-lag filter
   of Winter's *Biomechanics and Motor Control of Human Movement*) is the usual choice for arm
   movements. Each run of present samples is filtered on its own; runs too short for the filter's
   padding are left unfiltered and counted.
4. **Functional glenohumeral centre** (``gh_centre = "score"``): the SCoRE method (Ehrig et al.,
   J Biomech 2006): the point fixed in both the thorax and the upper-arm segment frames, by
   linear least squares over all frames (:func:`score_centre`). It replaces ``shoulder`` (often an
   acromion marker, which rides on the scapula). It needs the thorax markers IJ, PX, C7, T8 under
   the marker set and at least 3 upper-arm markers (file labels, ``gh_markers``) that move with the
   humerus — a cluster, or e.g. deltoid, lateral/medial arm and epicondyle markers.

Positions are ``(frames, 3)`` float64 arrays in millimetres, NaN = missing.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from armtrack.errors import InputError
from armtrack.limits.io.common import MarkerData, MarkerFileError
from armtrack.limits.io.quality import (
    DEFAULT_MAX_SPEED_MM_S,
    DEFAULT_SEGMENT_TOLERANCE,
    MarkerQuality,
    marker_quality,
)

if TYPE_CHECKING:
    from armtrack.limits.frames import ShoulderFrames

__all__ = [
    "SCORE_MIN_FRAMES",
    "THORAX_FOR_SCORE",
    "PreparedMarkers",
    "Preprocessing",
    "dropout_reasons",
    "fill_gaps",
    "lowpass",
    "model_preprocessing",
    "prepare_markers",
    "read_session_frames",
    "score_centre",
    "segment_poses",
]

log = logging.getLogger(__name__)

#: Thorax markers (our names) whose frame SCoRE uses.
THORAX_FOR_SCORE = ("IJ", "PX", "C7", "T8")

#: Fewest frames with thorax and upper-arm markers present that SCoRE solves on.
SCORE_MIN_FRAMES = 30

#: The markers the dropout check and the filters treat (ours; others pass through).
_CHECKED = ("shoulder", "elbow", "wrist", "neck", "IJ", "PX", "C7", "T8")


@dataclass(frozen=True)
class Preprocessing:
    """How markers are cleaned before shoulder frames (the module docstring gives the order)."""

    quality: bool = True
    """Find dropouts (zeros, NaN, jumps, segment lengths) and leave those samples out."""
    max_speed_mm_s: float = DEFAULT_MAX_SPEED_MM_S
    """Fastest plausible marker speed (mm/s) at the file's rate."""
    segment_tolerance: float = DEFAULT_SEGMENT_TOLERANCE
    """Allowed relative change of shoulder–elbow and elbow–wrist lengths from their medians."""
    fill_gaps: int = 0
    """Interpolate gaps of at most this many frames (0: off)."""
    fill_method: Literal["cubic", "linear"] = "cubic"
    """Interpolation of short gaps."""
    lowpass_hz: float | None = None
    """Cut-off of the zero-phase Butterworth low-pass (Hz); None: off."""
    lowpass_order: int = 2
    """Order of the Butterworth filter (run forward and back: twice this in effect)."""
    gh_centre: Literal["score"] | None = None
    """``"score"``: replace ``shoulder`` with the SCoRE functional glenohumeral centre."""
    gh_markers: tuple[str, ...] = ()
    """File labels of at least 3 upper-arm markers (for ``gh_centre="score"``)."""

    def check(self) -> None:
        """Raise :class:`InputError` on a value out of range (names the option)."""
        if (
            isinstance(self.fill_gaps, bool)
            or not isinstance(self.fill_gaps, int)
            or self.fill_gaps < 0
        ):
            raise InputError(f"--fill-gaps: expected a number of frames >= 0, got {self.fill_gaps}")
        if self.fill_method not in ("cubic", "linear"):
            raise InputError(
                f"--fill-method: expected 'cubic' or 'linear', got {self.fill_method!r}"
            )
        if self.lowpass_hz is not None and not (
            math.isfinite(self.lowpass_hz) and self.lowpass_hz > 0
        ):
            raise InputError(
                f"--lowpass-hz: expected a positive cut-off in Hz, got {self.lowpass_hz}"
            )
        if not (isinstance(self.lowpass_order, int) and 1 <= self.lowpass_order <= 8):
            raise InputError(f"--lowpass-order: expected 1 to 8, got {self.lowpass_order}")
        if self.gh_centre not in (None, "score"):
            raise InputError(f"--gh-centre: expected 'score', got {self.gh_centre!r}")
        if self.gh_centre == "score" and len(self.gh_markers) < 3:
            raise InputError(
                "--gh-centre score needs at least 3 upper-arm marker labels of the file: pass "
                "--gh-markers LABEL,LABEL,LABEL (markers on the humerus, e.g. a cluster or "
                f"deltoid/arm/epicondyle markers); got {len(self.gh_markers)}"
            )

    def to_dict(self) -> dict[str, Any]:
        """The settings as plain data (for the model's provenance)."""
        return {
            "quality": self.quality,
            "max_speed_mm_s": self.max_speed_mm_s,
            "segment_tolerance": self.segment_tolerance,
            "fill_gaps": self.fill_gaps,
            "fill_method": self.fill_method,
            "lowpass_hz": self.lowpass_hz,
            "lowpass_order": self.lowpass_order,
            "gh_centre": self.gh_centre,
            "gh_markers": list(self.gh_markers),
        }


@dataclass(frozen=True)
class PreparedMarkers:
    """Markers after :func:`prepare_markers` and what was done to them.

    Attributes:
        markers: our name → ``(frames, 3)`` mm, NaN = missing (after every step).
        quality: the dropout check on the markers as read (None when off).
        report: JSON-friendly counts of every step.
    """

    markers: dict[str, np.ndarray]
    quality: MarkerQuality | None
    report: dict[str, Any]


# ------------------------------------------------------------------------------ gaps and filter


def _runs(present: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` of each run of True."""
    d = np.diff(np.concatenate(([0], present.astype(np.int8), [0])))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def fill_gaps(x: np.ndarray, max_gap: int, method: str = "cubic") -> tuple[np.ndarray, int]:
    """Interpolate interior gaps of at most ``max_gap`` frames of one marker.

    Args:
        x: ``(frames, 3)`` positions, NaN = missing (a frame is missing if any coordinate is).
        max_gap: longest gap (frames) filled; longer ones and gaps at the ends stay NaN.
        method: ``"cubic"`` (a cubic spline through all present samples) or ``"linear"``.

    Returns:
        ``(filled copy, number of frames filled)``.

    Example:
        >>> x = 3.0 * np.arange(4.0).repeat(3).reshape(4, 3)
        >>> x[1:3] = np.nan
        >>> y, k = fill_gaps(x, 2, "linear"); k, y[:, 0].tolist()
        (2, [0.0, 3.0, 6.0, 9.0])
    """
    from scipy.interpolate import CubicSpline

    y = np.array(x, dtype=np.float64, copy=True)
    present = np.isfinite(y).all(axis=1)
    y[~present] = np.nan
    if max_gap <= 0 or present.sum() < 2:
        return y, 0
    t = np.flatnonzero(present)
    fill = np.zeros(len(y), dtype=bool)
    for a, b in _runs(~present):
        if a > 0 and b < len(y) and b - a <= max_gap:
            fill[a:b] = True
    if not fill.any():
        return y, 0
    idx = np.flatnonzero(fill)
    if method == "cubic" and len(t) >= 4:
        y[idx] = CubicSpline(t, y[t], axis=0)(idx)
    else:
        for c in range(3):
            y[idx, c] = np.interp(idx, t, y[t, c])
    return y, int(fill.sum())


def lowpass(
    x: np.ndarray, rate_hz: float, cutoff_hz: float, order: int = 2
) -> tuple[np.ndarray, int]:
    """Zero-phase Butterworth low-pass of one marker, run by run of present samples.

    Args:
        x: ``(frames, 3)`` positions, NaN = missing.
        rate_hz: sampling rate; ``cutoff_hz`` must be below half of it.
        order: the designed order (``filtfilt`` doubles it in effect).

    Returns:
        ``(filtered copy, frames left unfiltered because their run is too short)``.

    Raises:
        InputError: the cut-off is not below the Nyquist frequency.
    """
    from scipy.signal import butter, filtfilt

    if not cutoff_hz < 0.5 * rate_hz:
        raise InputError(
            f"--lowpass-hz {cutoff_hz:g}: must be below half the sampling rate ({0.5 * rate_hz:g} Hz)"
        )
    b, a = butter(order, cutoff_hz / (0.5 * rate_hz))
    pad = 3 * max(len(a), len(b))
    y = np.array(x, dtype=np.float64, copy=True)
    present = np.isfinite(y).all(axis=1)
    short = 0
    for s, e in _runs(present):
        if e - s > pad:
            y[s:e] = filtfilt(b, a, y[s:e], axis=0)
        else:
            short += e - s
    return y, short


# ----------------------------------------------------------------------------------------- SCoRE


def segment_poses(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rigid poses of a marker cluster relative to its first complete frame (Kabsch / SVD).

    Args:
        points: ``(frames, m, 3)`` positions of ``m >= 3`` markers on one segment, NaN = missing.

    Returns:
        ``(R (frames, 3, 3), p (frames, 3), ok (frames,))``: ``x_lab = R @ x_local + p`` with the
        local shape the first complete frame (centred); rows where ``ok`` is False are NaN.
    """
    n = points.shape[0]
    ok = np.isfinite(points).all(axis=(1, 2))
    R = np.full((n, 3, 3), np.nan)
    p = np.full((n, 3), np.nan)
    if not ok.any():
        return R, p, ok
    ref = points[np.flatnonzero(ok)[0]]
    ref = ref - ref.mean(axis=0)
    P = points[ok]
    c = P.mean(axis=1)
    H = np.einsum("mi,nmj->nij", ref, P - c[:, None, :])  # Σ ref ⊗ cur
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("nji,nkj->nik", Vt, U)))
    D = np.zeros((len(P), 3, 3))
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = d
    R[ok] = np.einsum("nji,njk,nlk->nil", Vt, D, U)  # V D Uᵀ
    p[ok] = c
    return R, p, ok


def score_centre(
    thorax: np.ndarray, upper_arm: np.ndarray, *, min_frames: int = SCORE_MIN_FRAMES
) -> tuple[np.ndarray, dict[str, float]]:
    """The SCoRE joint centre: the point fixed in both segments' frames (Ehrig et al. 2006).

    Solves ``R_t c_t + p_t = R_a c_a + p_a`` for the local points ``c_t``, ``c_a`` over all frames
    with both segments present (linear least squares), then returns, per frame, the midpoint of
    the two estimates (the thorax one alone where the arm is missing).

    Args:
        thorax: ``(frames, k, 3)`` mm, ``k >= 3`` thorax markers.
        upper_arm: ``(frames, m, 3)`` mm, ``m >= 3`` markers moving with the humerus.
        min_frames: fewest frames with both present.

    Returns:
        ``(centre (frames, 3) mm, NaN where the thorax is missing; {"frames", "rms_mm",
        "condition"})``: ``rms_mm`` is the root-mean-square distance between the two estimates.

    Raises:
        InputError: fewer than 3 markers on a segment, too few frames, or an arm that did not
            rotate enough for the centre to be determined.
    """
    for name, a in (("thorax", thorax), ("upper arm", upper_arm)):
        if a.ndim != 3 or a.shape[-1] != 3 or a.shape[1] < 3:
            raise InputError(
                f"SCoRE: {name}: expected (frames, >= 3 markers, 3) positions, got {a.shape}; "
                f"the functional centre needs 3 or more markers on each segment"
            )
    Rt, pt, okt = segment_poses(thorax)
    Ra, pa, oka = segment_poses(upper_arm)
    both = okt & oka
    nb = int(both.sum())
    if nb < min_frames:
        raise InputError(
            f"SCoRE: only {nb} frames have all thorax and upper-arm markers (need {min_frames}); "
            f"fill gaps (--fill-gaps) or choose markers that are seen more often"
        )
    A = np.concatenate((Rt[both], -Ra[both]), axis=2).reshape(-1, 6)
    b = (pa[both] - pt[both]).reshape(-1)
    sv = np.linalg.svd(A, compute_uv=False)
    cond = float(sv[0] / max(sv[-1], 1e-12))
    if cond > 1e4:
        raise InputError(
            f"SCoRE: the upper arm barely rotates relative to the thorax (condition {cond:.3g}); "
            f"the centre is undetermined: use a trial with arm movements in several directions"
        )
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    ct, ca = x[:3], x[3:]
    from_t = np.einsum("nij,j->ni", Rt, ct) + pt
    from_a = np.einsum("nij,j->ni", Ra, ca) + pa
    centre = np.where(oka[:, None], 0.5 * (from_t + from_a), from_t)
    rms = float(np.sqrt(np.mean(np.sum((from_t[both] - from_a[both]) ** 2, axis=1))))
    return centre, {"frames": nb, "rms_mm": rms, "condition": cond}


# ---------------------------------------------------------------------------------- the pipeline


def _raw_points(source: str | Path, units: str | None, labels: Sequence[str]) -> np.ndarray:
    """``(frames, len(labels), 3)`` mm of the file's labelled points (prefix and case ignored)."""
    from armtrack.limits.io.c3d import read_c3d_points
    from armtrack.limits.io.markerset import MarkerSet, apply_markerset
    from armtrack.limits.io.trc import read_trc_points

    path = Path(source)
    suffix = path.suffix.lower()
    if suffix == ".c3d":
        raw = read_c3d_points(path, units=units)
    elif suffix == ".trc":
        raw = read_trc_points(path, units=units)
    else:
        raise MarkerFileError(
            f"{path}: --gh-centre score reads upper-arm markers from .c3d or .trc files, not "
            f"{suffix or 'this file type'}; compute the centre elsewhere and map it as shoulder"
        )
    data = apply_markerset(raw, MarkerSet("--gh-markers", {lab: [lab] for lab in labels}))
    return np.stack([data.markers[lab] for lab in labels], axis=1)


def prepare_markers(
    data: MarkerData, pre: Preprocessing | None = None, *, units: str | None = None
) -> PreparedMarkers:
    """Run the preprocessing steps (module docstring) on markers read from a file.

    Args:
        data: markers as :func:`armtrack.limits.io.read_markers` gives them.
        pre: the steps (default :class:`Preprocessing`: dropout check only).
        units: the ``--units`` the file was read with (SCoRE re-reads its upper-arm markers).

    Returns:
        :class:`PreparedMarkers`.

    Raises:
        InputError: a bad option, a low-pass without a sampling rate, or SCoRE without what it
            needs (thorax markers, 3 upper-arm markers, enough arm rotation).
    """
    pre = pre or Preprocessing()
    pre.check()
    markers = {k: np.asarray(v, dtype=np.float64) for k, v in data.markers.items()}
    report: dict[str, Any] = {"settings": pre.to_dict()}
    checked = [k for k in _CHECKED if k in markers]
    quality = None
    if pre.quality:
        quality = marker_quality(
            markers,
            data.rate_hz,
            names=checked,
            max_speed_mm_s=pre.max_speed_mm_s,
            segment_tolerance=pre.segment_tolerance,
        )
        markers = quality.masked(markers)
        report["quality"] = quality.report()
    if pre.lowpass_hz is not None and data.rate_hz is None:
        raise InputError(
            f"{data.source}: --lowpass-hz needs the sampling rate, which this file does not give "
            f"(CSV); filter the markers before writing the CSV, or use a .c3d/.trc file"
        )
    if pre.gh_centre == "score":
        lack = [m for m in THORAX_FOR_SCORE if m not in markers]
        if lack:
            raise InputError(
                f"{data.source}: --gh-centre score needs the thorax markers IJ, PX, C7, T8 in the "
                f"marker set; missing {', '.join(lack)}"
            )
        arm = _raw_points(data.source, units, pre.gh_markers)
        arm = np.where((arm == 0.0).all(axis=-1, keepdims=True), np.nan, arm)
        arm_markers = {f"gh:{i}": arm[:, i] for i in range(arm.shape[1])}
    else:
        arm_markers = {}
    filled: dict[str, int] = {}
    unfiltered: dict[str, int] = {}
    for k in [*checked, *arm_markers]:
        x = markers[k] if k in markers else arm_markers[k]
        if pre.fill_gaps > 0:
            x, filled[k] = fill_gaps(x, pre.fill_gaps, pre.fill_method)
        if pre.lowpass_hz is not None:
            x, unfiltered[k] = lowpass(x, float(data.rate_hz), pre.lowpass_hz, pre.lowpass_order)  # type: ignore[arg-type]
        if k in markers:
            markers[k] = x
        else:
            arm_markers[k] = x
    if pre.fill_gaps > 0:
        report["gaps_filled_frames"] = {k: v for k, v in filled.items() if not k.startswith("gh:")}
    if pre.lowpass_hz is not None:
        report["lowpass_unfiltered_frames"] = {
            k: v for k, v in unfiltered.items() if not k.startswith("gh:")
        }
    if pre.gh_centre == "score":
        thorax = np.stack([markers[m] for m in THORAX_FOR_SCORE], axis=1)
        arm = np.stack(list(arm_markers.values()), axis=1)
        centre, info = score_centre(thorax, arm)
        if "shoulder" in markers:
            d = np.linalg.norm(centre - markers["shoulder"], axis=1)
            d = d[np.isfinite(d)]
            info["median_offset_from_shoulder_marker_mm"] = float(np.median(d)) if d.size else None
        markers["shoulder"] = centre
        report["gh_centre"] = {"method": "score", "markers": list(pre.gh_markers), **info}
        log.info(
            "%s: SCoRE centre, rms %.1f mm over %d frames",
            data.source,
            info["rms_mm"],
            info["frames"],
        )
    return PreparedMarkers(markers=markers, quality=quality, report=report)


def _relabel(reasons: Sequence[str], quality: MarkerQuality | None) -> list[str]:
    """Per-frame reasons, with a frame that a dropout made unusable named for the dropout."""
    out = list(reasons)
    if quality is None:
        return out
    for i in range(len(out)):
        if quality.bad_frames[i] and (out[i] == "" or out[i].startswith("missing marker")):
            why = [
                r
                for r in ("zero", "jump", "segment")
                if any(f[r][i] for f in quality.flags.values())
            ]
            if why:
                out[i] = f"marker dropout ({why[0]})"
    return out


def _counts(reasons: Sequence[str]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for r in reasons:
        if r:
            counts[r] = counts.get(r, 0) + 1
    return counts


def model_preprocessing(model: object) -> Preprocessing:
    """The :class:`Preprocessing` a model was fitted with (its provenance), else the default."""
    opts = getattr(model, "provenance", {}).get("read_options") or {}
    saved = opts.get("preprocessing")
    if not isinstance(saved, Mapping):
        return Preprocessing()
    known = {k: v for k, v in saved.items() if k in Preprocessing.__dataclass_fields__}
    known["gh_markers"] = tuple(known.get("gh_markers") or ())
    return Preprocessing(**known)


def dropout_reasons(
    data: MarkerData, reasons: Sequence[str], pre: Preprocessing | None = None
) -> list[str]:
    """``reasons`` (one per frame, ``""`` = usable) with frames that have a marker dropout in
    ``data`` marked ``"marker dropout (zero|jump|segment)"``.

    For checks, which judge the markers as read (no gap filling, filter or functional centre)
    with the dropout bounds of ``pre``.
    """
    pre = pre or Preprocessing()
    if not pre.quality:
        return list(reasons)
    markers = {k: np.asarray(v, dtype=np.float64) for k, v in data.markers.items()}
    quality = marker_quality(
        markers,
        data.rate_hz,
        names=[k for k in _CHECKED if k in markers],
        max_speed_mm_s=pre.max_speed_mm_s,
        segment_tolerance=pre.segment_tolerance,
    )
    return _relabel(reasons, quality)


def read_session_frames(
    path: str | Path,
    *,
    markerset: str | Path | Mapping[str, object] | None = None,
    units: str | None = None,
    joint: str | None = None,
    side: Literal["right", "left"] = "right",
    reference: Literal["auto", "isb", "lab"] = "auto",
    min_elbow_flexion_deg: float = 20.0,
    preprocessing: Preprocessing | None = None,
) -> tuple[ShoulderFrames, MarkerData, dict[str, Any]]:
    """Read a marker file, preprocess it and compute its shoulder frames.

    Returns:
        ``(frames, data as read, report)``; the report is :meth:`ShoulderFrames.report` with
        frames dropped for a dropout counted as ``"marker dropout (zero|jump|segment)"`` and the
        preprocessing counts under ``"preprocessing"``.

    Raises:
        InputError: unreadable file, bad options, or markers that cannot give the frames.
    """
    from armtrack.limits.frames import frames_from_markers
    from armtrack.limits.io.read import read_markers

    data = read_markers(path, markerset=markerset, units=units, joint=joint, side=side)
    prepared = prepare_markers(data, preprocessing, units=units)
    try:
        frames = frames_from_markers(
            prepared.markers,
            side=side,
            reference=reference,
            min_elbow_flexion_deg=min_elbow_flexion_deg,
        )
    except ValueError as err:
        raise InputError(f"{path}: {err}") from None
    rep = frames.report()
    rep["dropped_by_reason"] = _counts(_relabel(frames.reasons, prepared.quality))
    rep["preprocessing"] = prepared.report
    return frames, data, rep
