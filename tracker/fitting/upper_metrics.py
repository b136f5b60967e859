"""The upper-body tracker's metrics: one definition, used by every report (metrics.json).

Inputs are per-frame arrays (:class:`UpperBodyTrack`, numpy, NaN where unknown) of the estimate
and of the truth, in the conventions of :mod:`armtrack.tracker.fitting.upper_kinematics` (joints
in :data:`~armtrack.tracker.fitting.upper_kinematics.JOINT_NAMES` order, shoulder quaternions
(w, x, y, z) in the ISB thorax frame in the right-arm convention, the left arm mirrored as
:mod:`armtrack.limits.frames` mirrors it). Definitions (angles in degrees, lengths in mm):

* ``mpjpe_mm``: per frame, the mean over the six joints (shoulders, elbows, wrists) of the
  distance between estimate and truth; frames with any of the twelve positions unknown are left out;
* ``thorax_position_mm``: distance between the thorax origins (IJ); ``thorax_orientation_deg``:
  the angle of ``R_estᵀ R_true``;
* per arm: ``shoulder_deg`` the geodesic angle between the shoulder rotations; ``twist_deg`` the
  absolute difference (wrapped to [0, 180]) of the twists of
  :func:`armtrack.limits.rotations.decompose_swing_twist`, **only on observable frames**, those
  whose true elbow flexion is at least :data:`OBSERVABLE_FLEXION_DEG` (30°); ``elbow_deg`` and
  ``pronation_deg`` the absolute wrapped differences;
* per arm: ``half_turn_rate`` = observable frames with a twist error above
  :data:`HALF_TURN_DEG` (90°) / observable frames; ``backwards_elbow_rate`` = frames whose
  *fitted* flexion is below :data:`BACKWARDS_ELBOW_DEG` (−10°) / frames with a fitted flexion (no
  truth needed); ``inverted_rate`` = frames that are either / frames with a fitted flexion;
* ``sizes``: per body measure (:func:`armtrack.tracker.fitting.upper_body.size_measures`), the error
  ``100 (est − true) / true`` in %, and the largest absolute one;
* ``status``: frames per status string (``ok``, ``lost``, …).

Frames whose status is in ``excluded_status`` (default :data:`EXCLUDED_STATUS`: ``lost`` and
``no_data``, the frames without a fitted pose of their own) are left out of every error and
rate (they are counted in ``status``). Each error is summarised by :func:`summarise` (``frames``,
``mean``, ``median``, ``p95``, ``max``; ``None`` where no frame counts), so the dict is JSON-ready.

Example:
    >>> import numpy as np
    >>> j = np.zeros((2, 6, 3)); e = j.copy(); e[:, :, 0] = 3.0
    >>> upper_body_metrics(UpperBodyTrack(joints_mm=e), UpperBodyTrack(joints_mm=j))["mpjpe_mm"]["mean"]
    3.0
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from armtrack.limits.rotations import decompose_swing_twist, geodesic_angle
from armtrack.tracker.fitting.upper_body import UpperBodySizes, size_measures
from armtrack.tracker.fitting.upper_kinematics import SIDES, UpperBodyParams, UpperBodyPose

__all__ = [
    "BACKWARDS_ELBOW_DEG",
    "EXCLUDED_STATUS",
    "HALF_TURN_DEG",
    "OBSERVABLE_FLEXION_DEG",
    "UpperBodyTrack",
    "per_frame_errors",
    "size_errors",
    "summarise",
    "upper_body_metrics",
]

#: Twist is scored only on frames whose true elbow flexion is at least this (degrees).
OBSERVABLE_FLEXION_DEG = 30.0
#: A twist error above this (degrees) on an observable frame is a half turn.
HALF_TURN_DEG = 90.0
#: A fitted elbow flexion below this (degrees) is a backwards elbow.
BACKWARDS_ELBOW_DEG = -10.0
#: Frame statuses left out of every error and rate: ``lost`` (no pose explains the data) and
#: ``no_data`` (too few points: the last pose is carried, not fitted).
EXCLUDED_STATUS = ("lost", "no_data")

_SHAPES = {
    "joints_mm": (6, 3),
    "T_world_thorax": (4, 4),
    "shoulder_q": (2, 4),
    "elbow_rad": (2,),
    "pronation_rad": (2,),
}


@dataclass(frozen=True)
class UpperBodyTrack:
    """Per-frame values of an estimate or of the truth (numpy float64; NaN = unknown; a field
    left ``None`` is not scored).

    Attributes:
        joints_mm: ``(F, 6, 3)`` joints in ``JOINT_NAMES`` order, world mm.
        T_world_thorax: ``(F, 4, 4)`` thorax poses, mm.
        shoulder_q: ``(F, 2, 4)`` shoulder rotations (w, x, y, z), right then left (right-arm
            convention, left mirrored).
        elbow_rad: ``(F, 2)`` elbow flexion.
        pronation_rad: ``(F, 2)`` pronation.

    Raises:
        ValueError: a field of another shape, or fields with different frame counts.
    """

    joints_mm: np.ndarray | None = None
    T_world_thorax: np.ndarray | None = None
    shoulder_q: np.ndarray | None = None
    elbow_rad: np.ndarray | None = None
    pronation_rad: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = None
        for name, dims in _SHAPES.items():
            v = getattr(self, name)
            if v is None:
                continue
            a = np.asarray(v, dtype=np.float64)
            if a.ndim != 1 + len(dims) or a.shape[1:] != dims:
                raise ValueError(
                    f"{name}: expected shape (frames, {', '.join(map(str, dims))}), got {a.shape}"
                )
            if n is not None and a.shape[0] != n:
                raise ValueError(
                    f"{name}: expected {n} frames like the other fields, got {a.shape[0]}"
                )
            n = a.shape[0]
            object.__setattr__(self, name, a)

    @property
    def n_frames(self) -> int:
        for name in _SHAPES:
            v = getattr(self, name)
            if v is not None:
                return int(v.shape[0])
        return 0

    @classmethod
    def from_fit(cls, params: UpperBodyParams, pose: UpperBodyPose) -> UpperBodyTrack:
        """The arrays of fitted parameters and their pose, batch ``(F,)``."""

        def a(t: torch.Tensor) -> np.ndarray:
            return t.detach().to(device="cpu", dtype=torch.float64).numpy()

        b = pose.batch_shape
        return cls(
            joints_mm=a(pose.joints_mm),
            T_world_thorax=a(pose.T_world_thorax),
            shoulder_q=a(params.shoulder_q.expand(*b, 2, 4)),
            elbow_rad=a(params.elbow_rad.expand(*b, 2)),
            pronation_rad=a(params.pronation_rad.expand(*b, 2)),
        )


def _wrap_deg(x: np.ndarray) -> np.ndarray:
    """Angles wrapped to [−180, 180)."""
    return (x + 180.0) % 360.0 - 180.0


def _rows(*arrays: np.ndarray) -> np.ndarray:
    """``(F,)`` bool: every value of each array's row is finite."""
    ok = np.ones(arrays[0].shape[0], dtype=bool)
    for a in arrays:
        ok &= np.isfinite(a.reshape(a.shape[0], -1)).all(-1)
    return ok


def _nan(shape: tuple[int, ...]) -> np.ndarray:
    return np.full(shape, math.nan)


def per_frame_errors(est: UpperBodyTrack, truth: UpperBodyTrack) -> dict[str, np.ndarray]:
    """The per-frame errors of the module docstring (NaN where a frame does not count).

    Returns:
        ``mpjpe_mm``, ``thorax_position_mm``, ``thorax_orientation_deg`` ``(F,)``;
        ``shoulder_deg``, ``twist_deg``, ``elbow_deg``, ``pronation_deg``, ``observable``,
        ``half_turn``, ``backwards_elbow``, ``inverted`` ``(F, 2)`` (the last four 1.0 / 0.0 /
        NaN); keys whose inputs are missing are absent.

    Raises:
        ValueError: estimate and truth with different frame counts.
    """
    n = est.n_frames
    if truth.n_frames not in (0, n) and n:
        raise ValueError(f"truth: expected {n} frames like the estimate, got {truth.n_frames}")
    out: dict[str, np.ndarray] = {}
    if est.joints_mm is not None and truth.joints_mm is not None:
        ok = _rows(est.joints_mm, truth.joints_mm)
        e = _nan((n,))
        e[ok] = np.linalg.norm(est.joints_mm[ok] - truth.joints_mm[ok], axis=-1).mean(-1)
        out["mpjpe_mm"] = e
    if est.T_world_thorax is not None and truth.T_world_thorax is not None:
        Te, Tt = est.T_world_thorax, truth.T_world_thorax
        ok = _rows(Te, Tt)
        pos, ang = _nan((n,)), _nan((n,))
        pos[ok] = np.linalg.norm(Te[ok, :3, 3] - Tt[ok, :3, 3], axis=-1)
        rel = np.swapaxes(Te[ok, :3, :3], -1, -2) @ Tt[ok, :3, :3]
        cos = np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
        ang[ok] = np.degrees(np.arccos(cos))
        out["thorax_position_mm"], out["thorax_orientation_deg"] = pos, ang
    true_flex = None if truth.elbow_rad is None else np.degrees(truth.elbow_rad)
    if est.shoulder_q is not None and truth.shoulder_q is not None:
        qe, qt = est.shoulder_q, truth.shoulder_q
        geo, tw = _nan((n, 2)), _nan((n, 2))
        for k in range(2):
            ok = _rows(qe[:, k], qt[:, k])
            if ok.any():
                a = torch.as_tensor(qe[ok, k])
                b = torch.as_tensor(qt[ok, k])
                a = a / torch.linalg.vector_norm(a, dim=-1, keepdim=True)
                b = b / torch.linalg.vector_norm(b, dim=-1, keepdim=True)
                geo[ok, k] = np.degrees(geodesic_angle(a, b).numpy())
                te = decompose_swing_twist(a)[2].numpy()
                tt = decompose_swing_twist(b)[2].numpy()
                tw[ok, k] = np.abs(_wrap_deg(te - tt))
        out["shoulder_deg"] = geo
        if true_flex is not None:
            with np.errstate(invalid="ignore"):
                observable = np.where(
                    np.isfinite(true_flex), true_flex >= OBSERVABLE_FLEXION_DEG, False
                )
            tw = np.where(observable, tw, math.nan)
            out["twist_deg"] = tw
            out["observable"] = np.where(np.isfinite(tw), 1.0, math.nan)
            with np.errstate(invalid="ignore"):
                out["half_turn"] = np.where(
                    np.isfinite(tw), (tw > HALF_TURN_DEG).astype(float), math.nan
                )
    if est.elbow_rad is not None:
        fe = np.degrees(est.elbow_rad)
        with np.errstate(invalid="ignore"):
            back = np.where(np.isfinite(fe), (fe < BACKWARDS_ELBOW_DEG).astype(float), math.nan)
        out["backwards_elbow"] = back
        half = out.get("half_turn")
        inv = back.copy()
        if half is not None:
            inv = np.where(
                np.isfinite(back), np.maximum(back, np.nan_to_num(half, nan=0.0)), math.nan
            )
        out["inverted"] = inv
        if true_flex is not None:
            out["elbow_deg"] = np.abs(_wrap_deg(fe - true_flex))
    if est.pronation_rad is not None and truth.pronation_rad is not None:
        out["pronation_deg"] = np.abs(
            _wrap_deg(np.degrees(est.pronation_rad - truth.pronation_rad))
        )
    return out


def summarise(x: np.ndarray) -> dict[str, float | int | None]:
    """``frames`` (finite values), ``mean``, ``median``, ``p95``, ``max`` of ``x`` (``None`` if
    no value is finite)."""
    v = np.asarray(x, dtype=np.float64).reshape(-1)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"frames": 0, "mean": None, "median": None, "p95": None, "max": None}
    return {
        "frames": int(v.size),
        "mean": float(v.mean()),
        "median": float(np.median(v)),
        "p95": float(np.percentile(v, 95)),
        "max": float(v.max()),
    }


def _rate(flags: np.ndarray) -> dict[str, float | int | None]:
    f = flags[np.isfinite(flags)]
    return {
        "count": int(f.sum()),
        "frames": int(f.size),
        "rate": float(f.mean()) if f.size else None,
    }


def size_errors(
    est: UpperBodySizes | Mapping[str, float], truth: UpperBodySizes | Mapping[str, float]
) -> dict[str, object]:
    """Body-size errors in %: ``100 (est − true) / true`` per measure both sides state (named as
    :func:`armtrack.tracker.fitting.upper_body.size_measures`), and the largest absolute one."""
    e = size_measures(est) if isinstance(est, UpperBodySizes) else dict(est)
    t = size_measures(truth) if isinstance(truth, UpperBodySizes) else dict(truth)
    pct = {
        k: 100.0 * (float(e[k]) - float(t[k])) / float(t[k])
        for k in sorted(set(e) & set(t))
        if math.isfinite(float(e[k])) and math.isfinite(float(t[k])) and float(t[k]) != 0.0
    }
    return {
        "percent": pct,
        "max_abs_percent": max((abs(v) for v in pct.values()), default=None),
    }


def upper_body_metrics(
    est: UpperBodyTrack,
    truth: UpperBodyTrack,
    *,
    status: Sequence[str] | None = None,
    est_sizes: UpperBodySizes | Mapping[str, float] | None = None,
    true_sizes: UpperBodySizes | Mapping[str, float] | None = None,
    excluded_status: Sequence[str] = EXCLUDED_STATUS,
) -> dict[str, object]:
    """The metrics of a tracked sequence as a JSON-friendly dict (the module docstring defines them).

    Args:
        est: the fitted per-frame values.
        truth: the true per-frame values (NaN rows: frames without truth).
        status: ``(F,)`` per-frame status strings of the fit (``None``: every frame ``ok``).
        est_sizes, true_sizes: the fitted and true body sizes or measures (``sizes`` is left
            out unless both are given).
        excluded_status: statuses whose frames no error or rate counts.

    Raises:
        ValueError: arrays, truth and status with different frame counts.
    """
    n = est.n_frames
    st = ["ok"] * n if status is None else [str(s) for s in status]
    if len(st) != n:
        raise ValueError(f"status: expected {n} entries (one per frame), got {len(st)}")
    keep = np.array([s not in set(excluded_status) for s in st], dtype=bool)
    errs = per_frame_errors(est, truth)
    for v in errs.values():
        v[~keep] = math.nan
    out: dict[str, object] = {
        "frames": n,
        "frames_scored": int(keep.sum()),
        "status": dict(Counter(st)),
        "definitions": {
            "observable_flexion_deg": OBSERVABLE_FLEXION_DEG,
            "half_turn_deg": HALF_TURN_DEG,
            "backwards_elbow_deg": BACKWARDS_ELBOW_DEG,
            "excluded_status": list(excluded_status),
        },
    }
    for k in ("mpjpe_mm", "thorax_position_mm", "thorax_orientation_deg"):
        if k in errs:
            out[k] = summarise(errs[k])
    arms: dict[str, object] = {}
    for i, side in enumerate(SIDES):
        arm: dict[str, object] = {}
        for k in ("shoulder_deg", "twist_deg", "elbow_deg", "pronation_deg"):
            if k in errs:
                arm[k] = summarise(errs[k][:, i])
        for k, name in (
            ("half_turn", "half_turn"),
            ("backwards_elbow", "backwards_elbow"),
            ("inverted", "inverted"),
        ):
            if k in errs:
                arm[name] = _rate(errs[k][:, i])
        arms[side] = arm
    out["arms"] = arms
    for k in ("half_turn", "backwards_elbow", "inverted"):
        if k in errs:
            out[k] = _rate(errs[k])
    if est_sizes is not None and true_sizes is not None:
        out["sizes"] = size_errors(est_sizes, true_sizes)
    return out
