"""Assertions on a tracked sequence, with the project's metric definitions and precise messages.

Each helper raises :class:`AssertionError` (so pytest reports it as a failed test) whose
message names the arm, the offending frames with their values, and the definition used, e.g.::

    right arm: 3 half turns on 4 observable frames (twist error > 90° on frames whose true
    elbow flexion is >= 30°): frames 8 (179°), 9 (180°), 10 (179°)

The definitions are those of :mod:`armtrack.tracker.fitting.upper_metrics`
(:func:`~armtrack.tracker.fitting.upper_metrics.per_frame_errors`,
:data:`~armtrack.tracker.fitting.upper_metrics.OBSERVABLE_FLEXION_DEG`,
:data:`~armtrack.tracker.fitting.upper_metrics.HALF_TURN_DEG`,
:data:`~armtrack.tracker.fitting.upper_metrics.BACKWARDS_ELBOW_DEG`), and estimates are turned
into a track exactly as the tracking stage does before it writes ``metrics.json``. As there,
frames whose status is ``lost`` are left out (``excluded_status``). A check with no frame to
score fails rather than passing vacuously.

``poses`` is a list of :class:`armtrack.tracker.fitting.upper_track.UpperFramePose` (frames
named by their ``frame``) or an :class:`UpperBodyTrack` (frames named by row); ``truth`` an
:class:`UpperBodyTrack` with a row per pose, or a :class:`armtrack.testing.traps.TwistTrap`.

Example:
    >>> from armtrack.testing.traps import twist_trap
    >>> trap = twist_trap()
    >>> assert_no_half_turns(trap.truth, trap)  # the truth has no half turns
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from armtrack.testing.traps import TwistTrap
from armtrack.tracker.fitting.upper_kinematics import SIDES
from armtrack.tracker.fitting.upper_metrics import (
    BACKWARDS_ELBOW_DEG,
    HALF_TURN_DEG,
    OBSERVABLE_FLEXION_DEG,
    UpperBodyTrack,
    per_frame_errors,
)

__all__ = [
    "as_track",
    "assert_mpjpe_below",
    "assert_no_backwards_elbows",
    "assert_no_half_turns",
    "assert_twist_within",
]

#: How many offending frames a message lists before "…".
_SHOWN = 8
_OBSERVABLE = f"on frames whose true elbow flexion is >= {OBSERVABLE_FLEXION_DEG:g}°"


def as_track(poses: Sequence[Any] | UpperBodyTrack) -> tuple[UpperBodyTrack, list[int], list[str]]:
    """``(track, frame numbers, statuses)`` of ``poses`` (module docstring).

    The poses' track is the one the tracking stage scores
    (:mod:`armtrack.tracker.stages.upper_track`); a track's frames are its rows, all ``ok``.

    Raises:
        TypeError: anything else.
    """
    if isinstance(poses, UpperBodyTrack):
        n = poses.n_frames
        return poses, list(range(n)), ["ok"] * n
    from armtrack.tracker.fitting.upper_track import UpperFramePose
    from armtrack.tracker.stages.upper_track import estimate_track

    rows = list(poses)
    bad = [type(p).__name__ for p in rows if not isinstance(p, UpperFramePose)]
    if bad:
        raise TypeError(
            f"poses: expected a list of UpperFramePose (track_upper_clouds) or an UpperBodyTrack, "
            f"got a list with {bad[0]}"
        )
    return estimate_track(rows), [p.frame for p in rows], [p.status for p in rows]


def _truth(truth: UpperBodyTrack | TwistTrap, n: int) -> UpperBodyTrack:
    t = truth.truth if isinstance(truth, TwistTrap) else truth
    if not isinstance(t, UpperBodyTrack):
        raise TypeError(f"truth: expected an UpperBodyTrack or a TwistTrap, got {type(t).__name__}")
    if t.n_frames != n:
        raise ValueError(
            f"truth: expected {n} frames (one per pose, in the same order), got {t.n_frames}"
        )
    return t


def _sides(side: str | None) -> list[int]:
    if side is None:
        return [0, 1]
    if side not in SIDES:
        raise ValueError(f"side: expected one of {SIDES} or None (both arms), got {side!r}")
    return [SIDES.index(side)]


def _scored(
    poses: Sequence[Any] | UpperBodyTrack,
    truth: UpperBodyTrack | TwistTrap | None,
    excluded_status: Sequence[str],
) -> tuple[UpperBodyTrack, dict[str, np.ndarray], list[int], str]:
    """The estimate's track, its per-frame errors (excluded frames NaN), frame numbers and a
    note on the excluded frames."""
    est, frames, status = as_track(poses)
    t = UpperBodyTrack() if truth is None else _truth(truth, est.n_frames)
    errs = per_frame_errors(est, t)
    drop = np.array([s in set(excluded_status) for s in status], dtype=bool)
    for v in errs.values():
        v[drop] = math.nan
    note = ""
    if drop.any():
        note = f" ({int(drop.sum())} {'/'.join(sorted(set(excluded_status)))} frame(s) left out)"
    return est, errs, frames, note


def _column(errs: dict[str, np.ndarray], key: str, what: str) -> np.ndarray:
    if key not in errs:
        raise ValueError(f"poses, truth: expected {what} in both, one of them has none")
    return errs[key]


def _listing(
    frames: list[int], values: np.ndarray, idx: np.ndarray, unit: str, *, worst: bool = False
) -> str:
    """``"8 (179°), 9 (180°), …"``: frames ``idx`` (the largest values first with ``worst``)."""
    if worst:
        idx = idx[np.argsort(-values[idx], kind="stable")]
    digits = 0 if unit == "°" else 1
    shown = ", ".join(f"{frames[i]} ({values[i]:.{digits}f}{unit})" for i in idx[:_SHOWN])
    return shown + (", …" if len(idx) > _SHOWN else "")


def assert_no_half_turns(
    poses: Sequence[Any] | UpperBodyTrack,
    truth: UpperBodyTrack | TwistTrap,
    *,
    side: str | None = None,
    excluded_status: Sequence[str] = ("lost",),
) -> None:
    """No observable frame's twist error exceeds :data:`HALF_TURN_DEG` (90°).

    Args:
        poses: the estimate (module docstring).
        truth: the truth, a row per pose, or the trap.
        side: ``"right"``, ``"left"`` or ``None`` (both arms).
        excluded_status: statuses whose frames are left out.

    Raises:
        AssertionError: half turns (the frames and their twist errors), or no observable frame.
    """
    __tracebackhide__ = True
    _, errs, frames, note = _scored(poses, truth, excluded_status)
    fails = []
    for i in _sides(side):
        tw = _column(errs, "twist_deg", "shoulder rotations (and true elbow flexions)")[:, i]
        obs = np.nonzero(np.isfinite(tw))[0]
        bad = obs[tw[obs] > HALF_TURN_DEG]
        where = f"twist error > {HALF_TURN_DEG:g}° {_OBSERVABLE}"
        if len(obs) == 0:
            fails.append(f"{SIDES[i]} arm: no observable frame to check ({where}){note}")
        elif len(bad):
            fails.append(
                f"{SIDES[i]} arm: {len(bad)} half turn(s) on {len(obs)} observable frames "
                f"({where}): frames {_listing(frames, tw, bad, '°')}{note}"
            )
    if fails:
        raise AssertionError("; ".join(fails))


def assert_no_backwards_elbows(
    poses: Sequence[Any] | UpperBodyTrack,
    *,
    side: str | None = None,
    excluded_status: Sequence[str] = ("lost",),
) -> None:
    """No frame's fitted elbow flexion is below :data:`BACKWARDS_ELBOW_DEG` (−10°); no truth
    needed.

    Raises:
        AssertionError: backwards elbows (the frames and their flexions), or no fitted frame.
    """
    __tracebackhide__ = True
    est, errs, frames, note = _scored(poses, None, excluded_status)
    back = errs.get("backwards_elbow")
    if back is None or est.elbow_rad is None:
        raise ValueError("poses: expected fitted elbow flexions, the track has none")
    flex = np.degrees(est.elbow_rad)
    fails = []
    for i in _sides(side):
        fit = np.nonzero(np.isfinite(back[:, i]))[0]
        bad = fit[back[fit, i] > 0.5]
        where = f"fitted flexion < {BACKWARDS_ELBOW_DEG:g}°"
        if len(fit) == 0:
            fails.append(f"{SIDES[i]} arm: no fitted frame to check ({where}){note}")
        elif len(bad):
            fails.append(
                f"{SIDES[i]} arm: {len(bad)} backwards elbow(s) on {len(fit)} frames ({where}): "
                f"frames {_listing(frames, flex[:, i], bad, '°')}{note}"
            )
    if fails:
        raise AssertionError("; ".join(fails))


def assert_twist_within(
    poses: Sequence[Any] | UpperBodyTrack,
    truth: UpperBodyTrack | TwistTrap,
    max_deg: float,
    *,
    quantile: float = 0.5,
    side: str | None = None,
    excluded_status: Sequence[str] = ("lost",),
) -> None:
    """The ``quantile`` (default the median) of the twist errors on observable frames is at most
    ``max_deg``, per arm (``np.quantile``, linear).

    Raises:
        AssertionError: a larger quantile (with the worst frames), or no observable frame.
        ValueError: ``quantile`` outside [0, 1] or a negative ``max_deg``.
    """
    __tracebackhide__ = True
    if not 0.0 <= quantile <= 1.0:
        raise ValueError(f"quantile: expected a number in [0, 1], got {quantile!r}")
    if not max_deg >= 0.0:
        raise ValueError(f"max_deg: expected a non-negative angle in degrees, got {max_deg!r}")
    _, errs, frames, note = _scored(poses, truth, excluded_status)
    name = "median" if quantile == 0.5 else f"{100 * quantile:g}th percentile"
    fails = []
    for i in _sides(side):
        tw = _column(errs, "twist_deg", "shoulder rotations (and true elbow flexions)")[:, i]
        obs = np.nonzero(np.isfinite(tw))[0]
        where = f"|twist error| {_OBSERVABLE}"
        if len(obs) == 0:
            fails.append(f"{SIDES[i]} arm: no observable frame to check ({where}){note}")
            continue
        v = float(np.quantile(tw[obs], quantile))
        if v > max_deg:
            fails.append(
                f"{SIDES[i]} arm: {name} twist error {v:.1f}° > {max_deg:g}° on {len(obs)} "
                f"observable frames ({where}): worst frames "
                f"{_listing(frames, tw, obs, '°', worst=True)}{note}"
            )
    if fails:
        raise AssertionError("; ".join(fails))


def assert_mpjpe_below(
    poses: Sequence[Any] | UpperBodyTrack,
    truth: UpperBodyTrack | TwistTrap,
    mm: float,
    *,
    excluded_status: Sequence[str] = ("lost",),
) -> None:
    """The mean per-joint position error (``mpjpe_mm``: per frame, the mean distance over the six
    joints; then the mean over frames) is below ``mm``.

    Raises:
        AssertionError: a larger mean (with the worst frames), or no frame with joints.
    """
    __tracebackhide__ = True
    _, errs, frames, note = _scored(poses, truth, excluded_status)
    e = _column(errs, "mpjpe_mm", "joint positions")
    ok = np.nonzero(np.isfinite(e))[0]
    where = "mean over frames of the mean distance over the six joints"
    if len(ok) == 0:
        raise AssertionError(f"MPJPE: no frame with joint positions to check ({where}){note}")
    m = float(e[ok].mean())
    if not m < mm:
        raise AssertionError(
            f"MPJPE {m:.1f} mm >= {mm:g} mm on {len(ok)} frames ({where}): worst frames "
            f"{_listing(frames, e, ok, ' mm', worst=True)}{note}"
        )
