"""Arm motions from keyframes: shoulder orientation + elbow flexion, interpolated per frame.

A keyframe gives the shoulder rotation (in the ISB thorax frame, X forward, Y up, Z right; the
convention of :mod:`armtrack.limits.frames`) either as a quaternion ``(w, x, y, z)``, real part first, or
in the **swing–twist** convention ``(elevation_deg, plane_deg, twist_deg)``:

* the humerus direction ``d`` has elevation ``θ`` (the angle from hanging, ``−Y``) in the plane
  ``φ = atan2(d·X, d·Z)``: ``φ = 0`` abducts toward ``+Z`` (sideways), ``φ = 90°`` flexes forward;
  so ``d = (sin θ sin φ, −cos θ, sin θ cos φ)``;
* ``R = S · REST_ROTATION · Rx(τ)``: ``S`` is the minimal rotation taking ``−Y`` to ``d`` (about
  the horizontal axis ``(−cos φ, 0, sin φ)`` by ``θ``) and ``Rx(τ)`` turns the arm about its own
  long axis (the local ``x``, the humerus). With the arm hanging and the forearm forward, positive
  ``τ`` swings the forearm out to the right (external rotation of a right arm).

``(0, φ, 0)`` is :data:`armtrack.limits.frames.REST_ROTATION` for every ``φ``.

Interpolation between consecutive keyframes: the shoulder by :func:`armtrack.limits.rotations.slerp`
(the shorter arc; put an extra keyframe in to turn by more than 180°), the elbow flexion
linearly, both driven by the same eased parameter ``s = ease(u)``, ``u`` the fraction of the
segment's frames. Easings: ``"linear"`` (``s = u``: constant speed, kinks at keyframes) and
``"smoothstep"`` (``s = 3u² − 2u³``: the arm starts and stops at every keyframe with zero
velocity, so the motion is C¹). Frames before the first / after the last keyframe hold it.

Example:
    >>> q = swing_twist_to_quaternion(torch.tensor(90.0), torch.tensor(90.0), torch.tensor(0.0))
    >>> from armtrack.limits.rotations import quaternion_apply
    >>> quaternion_apply(q, torch.tensor([1.0, 0.0, 0.0])).round(decimals=5) + 0.0  # humerus forward
    tensor([1., 0., 0.])
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass as std_dataclass
from typing import Literal

import torch
from pydantic import Field, model_validator
from pydantic.dataclasses import dataclass

from armtrack.checks import as_float_tensor, check_last_dims
from armtrack.config import STRICT_FINITE
from armtrack.limits.frames import REST_ROTATION
from armtrack.limits.rotations import (
    axis_angle_to_quaternion,
    canonical_quaternion,
    matrix_to_quaternion,
    quaternion_multiply,
    quaternion_to_matrix,
    sign_consistent,
    slerp,
)

__all__ = [
    "EASINGS",
    "Keyframe",
    "MotionConfig",
    "MotionSamples",
    "ease",
    "quaternion_to_swing_twist",
    "sample_motion",
    "swing_twist_to_quaternion",
]

EASINGS = ("linear", "smoothstep")
Easing = Literal["linear", "smoothstep"]


def swing_twist_to_quaternion(
    elevation_deg: torch.Tensor, plane_deg: torch.Tensor, twist_deg: torch.Tensor
) -> torch.Tensor:
    """Shoulder quaternions ``(..., 4)`` (w, x, y, z) from swing–twist angles ``(...)`` in degrees.

    ``R = S · REST_ROTATION · Rx(τ)`` (see the module docstring); smooth in all three angles,
    at zero elevation included (where the plane does not matter).
    """
    th = torch.deg2rad(as_float_tensor(elevation_deg, "elevation_deg"))
    ph = torch.deg2rad(as_float_tensor(plane_deg, "plane_deg").to(th))
    tau = torch.deg2rad(as_float_tensor(twist_deg, "twist_deg").to(th))
    th, ph, tau = torch.broadcast_tensors(th, ph, tau)
    z = torch.zeros_like(th)
    swing = axis_angle_to_quaternion(torch.stack((-torch.cos(ph) * th, z, torch.sin(ph) * th), -1))
    twist = axis_angle_to_quaternion(torch.stack((tau, z, z), -1))
    rest = matrix_to_quaternion(REST_ROTATION.to(th))
    return canonical_quaternion(quaternion_multiply(quaternion_multiply(swing, rest), twist))


def quaternion_to_swing_twist(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Inverse of :func:`swing_twist_to_quaternion`: ``(elevation_deg, plane_deg, twist_deg)``.

    Elevation in ``[0, 180]``, plane and twist in ``(−180, 180]``. The plane is undefined with the
    arm hanging (elevation 0, returned as 0 with the twist absorbing it) and straight up (180).
    Sign-invariant in ``q``.
    """
    q = as_float_tensor(q, "q")
    check_last_dims(q, "q", (4,), "shoulder quaternions (w, x, y, z)")
    R = quaternion_to_matrix(q / torch.linalg.vector_norm(q, dim=-1, keepdim=True))
    d = R[..., :, 0]
    th = torch.acos((-d[..., 1]).clamp(-1.0, 1.0))
    ph = torch.atan2(d[..., 0], d[..., 2])
    ph = torch.where(torch.sin(th) < 1e-7, torch.zeros_like(ph), ph)
    z = torch.zeros_like(th)
    swing = quaternion_to_matrix(
        axis_angle_to_quaternion(torch.stack((-torch.cos(ph) * th, z, torch.sin(ph) * th), -1))
    )
    M = REST_ROTATION.to(R).transpose(-1, -2) @ swing.transpose(-1, -2) @ R  # = Rx(τ)
    tau = torch.atan2(M[..., 2, 1], M[..., 1, 1])
    return torch.rad2deg(th), torch.rad2deg(ph), torch.rad2deg(tau)


@dataclass(config=STRICT_FINITE)
class Keyframe:
    """One keyframe: when, the shoulder orientation (one of two forms) and the elbow flexion."""

    frame: int | float | None = None
    """Frame index (may be fractional); give this or ``time_s``."""
    time_s: float | None = None
    """Time in seconds from the first frame (converted with the scene's fps); or ``frame``."""
    quaternion: tuple[float, float, float, float] | None = None
    """Shoulder rotation (w, x, y, z) in the ISB thorax frame; normalised on load. Or the angles."""
    elevation_deg: float | None = None
    """Swing–twist form: humerus elevation from hanging (−Y), degrees."""
    plane_deg: float | None = None
    """Swing–twist form: plane of elevation, ``atan2(d·X, d·Z)`` — 0 sideways, 90 forward, degrees."""
    twist_deg: float = 0.0
    """Swing–twist form: rotation about the humerus, degrees (positive: external at rest)."""
    elbow_flexion_deg: float = 90.0
    """Elbow flexion, degrees (0 straight, negative bent backwards)."""

    @model_validator(mode="after")
    def _one_of_each(self) -> Keyframe:
        if (self.frame is None) == (self.time_s is None):
            raise ValueError("give exactly one of 'frame' and 'time_s'")
        if (self.frame is not None and self.frame < 0) or (
            self.time_s is not None and self.time_s < 0
        ):
            raise ValueError("'frame' / 'time_s' must be ≥ 0")
        angles = self.elevation_deg is not None or self.plane_deg is not None
        if (self.quaternion is None) == (not angles):
            raise ValueError(
                "give the shoulder either as 'quaternion' [w, x, y, z] or as 'elevation_deg' + "
                "'plane_deg' (+ 'twist_deg'), not both and not neither"
            )
        if angles and (self.elevation_deg is None or self.plane_deg is None):
            raise ValueError("the swing–twist form needs both 'elevation_deg' and 'plane_deg'")
        if self.quaternion is not None and not self.twist_deg == 0.0:
            raise ValueError(
                "'twist_deg' belongs to the swing–twist form; fold it into 'quaternion'"
            )
        if self.quaternion is not None:
            n = math.sqrt(sum(c * c for c in self.quaternion))
            if not n > 1e-6 or not math.isfinite(n):
                raise ValueError(
                    f"'quaternion' {list(self.quaternion)} is not a rotation (norm {n:g})"
                )
        return self

    def frame_index(self, fps: float) -> float:
        """The keyframe's (fractional) frame index."""
        return float(self.frame) if self.frame is not None else float(self.time_s) * fps  # type: ignore[arg-type]

    def shoulder_quaternion(self, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        """``(4,)`` unit quaternion (w, x, y, z) of this keyframe's shoulder rotation."""
        if self.quaternion is not None:
            q = torch.tensor(self.quaternion, dtype=torch.float64)
            return (q / q.norm()).to(dtype)
        args = (
            torch.tensor(v, dtype=torch.float64)
            for v in (self.elevation_deg, self.plane_deg, self.twist_deg)
        )
        return swing_twist_to_quaternion(*args).to(dtype)


@dataclass(config=STRICT_FINITE)
class MotionConfig:
    """Keyframed motion of the arm."""

    keyframes: list[Keyframe] = Field(
        default_factory=lambda: [
            Keyframe(frame=0, elevation_deg=0.0, plane_deg=0.0, elbow_flexion_deg=90.0)
        ]
    )
    """Keyframes in increasing frame (or time) order; at least one."""
    easing: Easing = "smoothstep"
    """``"smoothstep"`` (stop at each keyframe, C¹) or ``"linear"`` (constant speed per segment)."""

    @model_validator(mode="after")
    def _some_keys(self) -> MotionConfig:
        if not self.keyframes:
            raise ValueError("'keyframes' needs at least one keyframe")
        return self


@std_dataclass(frozen=True)
class MotionSamples:
    """A motion sampled at integer frames.

    Attributes:
        frames: ``(F,)`` int64 frame indices.
        shoulder_q: ``(F, 4)`` float64 unit quaternions (w, x, y, z) in the thorax frame, signs
            continuous along the sequence.
        elbow_flexion_deg: ``(F,)`` float64.
    """

    frames: torch.Tensor
    shoulder_q: torch.Tensor
    elbow_flexion_deg: torch.Tensor


def ease(u: torch.Tensor, easing: Easing = "smoothstep") -> torch.Tensor:
    """Easing of the segment fraction ``u`` in ``[0, 1]`` (clamped): ``u`` or ``3u² − 2u³``."""
    u = u.clamp(0.0, 1.0)
    if easing == "linear":
        return u
    if easing == "smoothstep":
        return u * u * (3.0 - 2.0 * u)
    raise ValueError(f"easing: expected one of {EASINGS}, got {easing!r}")


def _continuous(q: torch.Tensor) -> torch.Tensor:
    """Signs continuous along ``(N, 4)`` (first ``w >= 0``); safe for ``N < 2``."""
    if q.shape[0] < 2:
        return canonical_quaternion(q) if q.shape[0] else q
    return sign_consistent(q, sequence=True)


def sample_motion(
    motion: MotionConfig, frames: Sequence[int] | torch.Tensor, fps: float = 30.0
) -> MotionSamples:
    """Evaluate a keyframed motion at integer frames.

    Args:
        motion: keyframes and easing.
        frames: frame indices to evaluate.
        fps: frames per second, for keyframes given by ``time_s``.

    Returns:
        :class:`MotionSamples` (float64).

    Raises:
        ValueError: keyframes not strictly increasing in time, or ``fps`` not positive.
    """
    if not fps > 0:
        raise ValueError(f"fps: expected a positive number, got {fps}")
    f = torch.as_tensor(frames, dtype=torch.int64).reshape(-1)
    keys = motion.keyframes
    kt = torch.tensor([k.frame_index(fps) for k in keys], dtype=torch.float64)
    if len(keys) > 1 and bool((kt[1:] <= kt[:-1]).any()):
        i = int(torch.nonzero(kt[1:] <= kt[:-1])[0]) + 1
        raise ValueError(
            f"motion.keyframes[{i}]: frame {float(kt[i]):g} does not come after keyframe {i - 1}'s "
            f"{float(kt[i - 1]):g}; keyframes must be in strictly increasing order"
        )
    kq = _continuous(torch.stack([k.shoulder_quaternion() for k in keys]))
    kb = torch.tensor([k.elbow_flexion_deg for k in keys], dtype=torch.float64)
    t = f.to(torch.float64)
    if len(keys) == 1:
        q = kq[0].expand(len(f), 4).clone()
        b = kb[0].expand(len(f)).clone()
    else:
        seg = (torch.searchsorted(kt, t, right=True) - 1).clamp(0, len(keys) - 2)
        t0, t1 = kt[seg], kt[seg + 1]
        s = ease((t - t0) / (t1 - t0), motion.easing)
        q = slerp(kq[seg], kq[seg + 1], s)
        b = kb[seg] + s * (kb[seg + 1] - kb[seg])
    q = _continuous(q)
    return MotionSamples(frames=f, shoulder_q=q, elbow_flexion_deg=b)
