"""Three baseline joint-limit models, fitted on the same range-of-motion quaternions.

Each model has ``fit(quaternions) -> model`` (a classmethod), ``contains(q) -> bool (...)``,
``project(q) -> q (..., 4)`` (its own clamp), ``penalty_residual(q) -> (...)`` and
``penalty(q) = penalty_residual(q)²`` (differentiable; radians outside, 0 inside: the maths are in
:mod:`armtrack.limits.baseline_penalty`) and a ``name``. Quaternions are (w, x, y, z), real part
first, shape ``(..., 4)``, shoulder frames in the ISB thorax frame (see
:mod:`armtrack.limits.frames`); ``q`` and ``−q`` get the same answers. Angles are in degrees
except the penalties' radians.

* :class:`EulerBox` — what rigs and motion-capture tools do: a box on Euler angles.
* :class:`SwingTwistCone` — what physics engines do (PhysX / Bullet style): an elliptical swing
  cone around the mean humerus direction and an independent twist interval.
* :class:`NearestNeighbourField` — valid within a radius of some recorded sample.

Circular angles (those that can wrap at ±180°) get their interval on the circle: the data are cut
at their largest empty gap, and the percentiles are taken on the unwrapped angles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from armtrack.checks import as_float_tensor, check_last_dims, check_unit_quaternion, flatten_batch
from armtrack.limits.baseline_penalty import (
    euler_box_residual,
    euler_zxy_rad,
    geodesic_excess,
    swing_twist_residual,
)
from armtrack.limits.frames import REST_ROTATION
from armtrack.limits.rotations import (
    axis_angle_to_quaternion,
    canonical_quaternion,
    matrix_to_quaternion,
    quaternion_apply,
    quaternion_conjugate,
    quaternion_mean,
    quaternion_multiply,
    quaternion_to_axis_angle,
    slerp,
)

__all__ = ["EulerBox", "NearestNeighbourField", "SwingTwistCone"]

_REST_Q = matrix_to_quaternion(REST_ROTATION)
_REST_CONJ = tuple(float(v) for v in quaternion_conjugate(_REST_Q).tolist())  # (w, x, y, z)
_TOL_DEG = 1e-9


def _quats(q: object, name: str = "q") -> torch.Tensor:
    t = as_float_tensor(q, name, dtype=torch.float64)
    check_last_dims(t, name, (4,), "quaternions (w, x, y, z)")
    return t / torch.linalg.vector_norm(t, dim=-1, keepdim=True).clamp_min(1e-300)


def _penalty_quats(q: object, check: bool) -> torch.Tensor:
    """``q`` for a penalty: validated unit quaternions ``(..., 4)`` in their own dtype and device
    (``check``), or trusted as such (the fast path: no checks, no synchronisation)."""
    return check_unit_quaternion(q, "q") if check else q  # type: ignore[return-value]


def _fit_data(q: object) -> torch.Tensor:
    t = _quats(q, "quaternions")
    if t.ndim != 2 or len(t) < 2:
        raise ValueError(f"quaternions: expected shape (n, 4) with n >= 2, got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(
            "quaternions: expected finite values; drop the frames that could not be evaluated"
        )
    return t


def _circular_interval(
    angles_deg: np.ndarray, low_pct: float, high_pct: float
) -> tuple[float, float]:
    """``(lo, hi)`` with ``hi − lo`` in [0, 360): percentiles of angles cut at their largest gap."""
    a = np.sort(np.mod(angles_deg, 360.0))
    gaps = np.diff(np.concatenate([a, [a[0] + 360.0]]))
    cut = int(np.argmax(gaps))
    start = a[(cut + 1) % len(a)]
    unwrapped = np.mod(angles_deg - start, 360.0) + start
    lo, hi = np.percentile(unwrapped, [low_pct, high_pct])
    lo_w = (lo + 180.0) % 360.0 - 180.0
    return float(lo_w), float(lo_w + (hi - lo))


def _in_circular(a: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    return torch.remainder(a - lo + _TOL_DEG, 360.0) <= (hi - lo) + 2 * _TOL_DEG


def _clamp_circular(a: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    inside = _in_circular(a, lo, hi)
    to_lo = torch.remainder(lo - a, 360.0)
    to_hi = torch.remainder(a - hi, 360.0)
    return torch.where(
        inside, a, torch.where(to_lo <= to_hi, torch.full_like(a, lo), torch.full_like(a, hi))
    )


def _check_pct(low_pct: float, high_pct: float) -> None:
    if not 0.0 <= low_pct < high_pct <= 100.0:
        raise ValueError(f"percentiles: expected 0 <= low < high <= 100, got {low_pct}, {high_pct}")


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EulerBox:
    """A box on intrinsic Z-X-Y Euler angles of the humerus (flexion, abduction, axial rotation).

    The humerus frame is the ISB one, ``H = R · REST_ROTATIONᵀ`` (identity with the arm hanging
    and the forearm forward), decomposed as ``H = Rz(flexion) · Rx(adduction) · Ry(rotation)``:
    flexion about the thorax's lateral axis (> 0 forward), then ab/adduction about the moved
    forward axis (> 0 toward the midline), then axial rotation about the humerus. This
    flexion–abduction–rotation order is the common rig and mocap choice (it avoids ISB Y-X-Y's
    gimbal lock with the arm at the side, at the price of one at ±90° ab/adduction).

    The box holds each angle between its ``low_pct`` and ``high_pct`` percentiles over the data
    (flexion and rotation as circular intervals). The clamp clamps each angle.

    Attributes:
        low_deg: ``(3,)`` lower bounds (flexion, adduction, rotation), degrees.
        high_deg: ``(3,)`` upper bounds, degrees (circular angles may exceed 180).
    """

    low_deg: tuple[float, float, float]
    high_deg: tuple[float, float, float]
    name: str = "euler_box"

    @staticmethod
    def angles_deg(q: object) -> torch.Tensor:
        """Z-X-Y Euler angles ``(..., 3)`` in degrees: flexion, adduction, axial rotation (the
        same function as :meth:`penalty_residual`'s, so the two agree at the gimbal lock too)."""
        return torch.rad2deg(euler_zxy_rad(_quats(q), _REST_CONJ))

    @staticmethod
    def from_angles_deg(angles_deg: torch.Tensor) -> torch.Tensor:
        """Quaternions ``(..., 4)`` from Z-X-Y angles ``(..., 3)`` in degrees (inverse of :meth:`angles_deg`)."""
        r = torch.deg2rad(as_float_tensor(angles_deg, "angles_deg", dtype=torch.float64))
        z = torch.zeros_like(r[..., 0])
        qz = torch.stack((torch.cos(r[..., 0] / 2), z, z, torch.sin(r[..., 0] / 2)), dim=-1)
        qx = torch.stack((torch.cos(r[..., 1] / 2), torch.sin(r[..., 1] / 2), z, z), dim=-1)
        qy = torch.stack((torch.cos(r[..., 2] / 2), z, torch.sin(r[..., 2] / 2), z), dim=-1)
        h = quaternion_multiply(quaternion_multiply(qz, qx), qy)
        return canonical_quaternion(quaternion_multiply(h, _REST_Q.expand_as(h)))

    @classmethod
    def fit(cls, quaternions: object, low_pct: float = 0.5, high_pct: float = 99.5) -> EulerBox:
        """Fit the box on ``(n, 4)`` quaternions: per-angle ``[low_pct, high_pct]`` percentiles.

        Example:
            >>> from armtrack.limits.synth import SyntheticSubject
            >>> q = SyntheticSubject().sample_valid(500, torch.Generator().manual_seed(0))
            >>> box = EulerBox.fit(q)
            >>> float(box.contains(q).double().mean()) > 0.95
            True
        """
        _check_pct(low_pct, high_pct)
        ang = cls.angles_deg(_fit_data(quaternions)).numpy()
        fa = _circular_interval(ang[:, 0], low_pct, high_pct)
        fc = _circular_interval(ang[:, 2], low_pct, high_pct)
        lb, hb = np.percentile(ang[:, 1], [low_pct, high_pct])
        return cls((fa[0], float(lb), fc[0]), (fa[1], float(hb), fc[1]))

    def contains(self, q: object) -> torch.Tensor:
        """Whether each ``q (..., 4)`` is inside the box: bool ``(...)``."""
        ang = self.angles_deg(q)
        lo, hi = self.low_deg, self.high_deg
        return (
            _in_circular(ang[..., 0], lo[0], hi[0])
            & (ang[..., 1] >= lo[1] - _TOL_DEG)
            & (ang[..., 1] <= hi[1] + _TOL_DEG)
            & _in_circular(ang[..., 2], lo[2], hi[2])
        )

    def project(self, q: object) -> torch.Tensor:
        """Clamp each Euler angle to its interval (inside poses unchanged): ``(..., 4)``."""
        q = _quats(q)
        ang = self.angles_deg(q)
        lo, hi = self.low_deg, self.high_deg
        out = torch.stack(
            (
                _clamp_circular(ang[..., 0], lo[0], hi[0]),
                ang[..., 1].clamp(lo[1], hi[1]),
                _clamp_circular(ang[..., 2], lo[2], hi[2]),
            ),
            dim=-1,
        )
        inside = self.contains(q)
        return torch.where(inside[..., None], q, self.from_angles_deg(out))

    def penalty_residual(self, q: object, *, check: bool = True) -> torch.Tensor:
        """The Euclidean norm of the three Euler angles' excesses beyond their intervals, ``(...)``.

        Flexion and rotation are measured on the circle (to the nearer end), ab/adduction on the
        line; 0 exactly where :meth:`contains` holds (which adds a 1e-9° tolerance). Within
        ``√eps`` of the gimbal lock (±90° ab/adduction) flexion and rotation pass no gradient.

        Differentiable in ``q`` by reverse- and forward-mode autograd; the same for ``q`` and
        ``−q``; its square :meth:`penalty` is C¹ across the boundary.

        Args:
            q: unit quaternions ``(..., 4)`` (w, x, y, z), float32 or float64, any device.
            check: ``True`` validates ``q`` (floating point, shape, finite, unit norm; else
                ``TypeError`` / ``ValueError``); ``False`` trusts a tensor of unit quaternions
                (an optimiser's inner loop).

        Returns:
            ``(...)`` radians, in the input's dtype and device.
        """
        t = _penalty_quats(q, check)
        lo = tuple(math.radians(v) for v in self.low_deg)
        hi = tuple(math.radians(v) for v in self.high_deg)
        return euler_box_residual(t, _REST_CONJ, lo, hi)

    def penalty(self, q: object, *, check: bool = True) -> torch.Tensor:
        """:meth:`penalty_residual` squared, ``(...)``, radians²."""
        return self.penalty_residual(q, check=check) ** 2


# --------------------------------------------------------------------------------------------
def _swing_twist(q_rel: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``q_rel = swing ⊗ twist`` about local x: swing vector ``(..., 2)`` (y, z; rad), twist (rad)."""
    w, x = q_rel[..., 0], q_rel[..., 1]
    sign = torch.where(w < 0, -1.0, 1.0).to(q_rel.dtype)
    twist = 2.0 * torch.atan2(sign * x, w.abs())
    z = torch.zeros_like(twist)
    qt = torch.stack((torch.cos(twist / 2), torch.sin(twist / 2), z, z), dim=-1)
    swing = quaternion_to_axis_angle(quaternion_multiply(q_rel, quaternion_conjugate(qt)))
    return swing[..., 1:], twist


def _from_swing_twist(swing_yz: torch.Tensor, twist: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(twist)
    qs = axis_angle_to_quaternion(torch.stack((z, swing_yz[..., 0], swing_yz[..., 1]), dim=-1))
    qt = torch.stack((torch.cos(twist / 2), torch.sin(twist / 2), z, z), dim=-1)
    return quaternion_multiply(qs, qt)


@dataclass(frozen=True)
class SwingTwistCone:
    """An elliptical swing cone plus a twist interval, as physics engines (PhysX, Bullet) limit joints.

    Relative to a reference orientation ``Q0`` whose local x (the humerus) is the mean humerus
    direction of the data, ``conj(Q0) ⊗ q = swing ⊗ twist`` with the twist about local x and the
    swing a rotation vector ``(0, s_y, s_z)`` perpendicular to it. Valid iff
    ``(s_y / A_y)² + (s_z / A_z)² ≤ 1`` and the twist is in ``[twist_lo, twist_hi]``.

    Fitting: ``Q0`` = the chordal mean rotation, turned minimally so that its x is the mean
    humerus direction, then about x so that the ellipse axes are the principal axes of the swing
    vectors; ``A_y``, ``A_z`` = the ``high_pct`` percentiles of ``|s_y|``, ``|s_z|``, scaled
    together so that ``high_pct`` % of the samples are inside the ellipse; the twist interval =
    the ``[low_pct, high_pct]`` percentiles. The clamp scales the swing radially onto the ellipse
    and clamps the twist.

    Attributes:
        reference: ``(4,)`` the reference orientation ``Q0``, (w, x, y, z).
        half_angles_deg: ``(A_y, A_z)`` in degrees.
        twist_deg: ``(twist_lo, twist_hi)`` in degrees.
    """

    reference: tuple[float, float, float, float]
    half_angles_deg: tuple[float, float]
    twist_deg: tuple[float, float]
    name: str = "swing_twist_cone"

    def _q0(self) -> torch.Tensor:
        return torch.tensor(self.reference, dtype=torch.float64)

    def swing_twist_deg(self, q: object) -> tuple[torch.Tensor, torch.Tensor]:
        """Swing vector ``(..., 2)`` (about local y, z) and twist ``(...)`` in degrees."""
        q = _quats(q)
        rel = quaternion_multiply(quaternion_conjugate(self._q0()).expand_as(q), q)
        s, t = _swing_twist(rel)
        return torch.rad2deg(s), torch.rad2deg(t)

    @classmethod
    def fit(
        cls, quaternions: object, low_pct: float = 0.5, high_pct: float = 99.5
    ) -> SwingTwistCone:
        """Fit cone and twist interval on ``(n, 4)`` quaternions (see the class docstring).

        Example:
            >>> from armtrack.limits.synth import SyntheticSubject
            >>> q = SyntheticSubject().sample_valid(500, torch.Generator().manual_seed(0))
            >>> cone = SwingTwistCone.fit(q)
            >>> bool(cone.contains(cone.project(-q)).all())
            True
        """
        _check_pct(low_pct, high_pct)
        q = _fit_data(quaternions)
        ex = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
        d = quaternion_apply(q, ex.expand(len(q), 3)).mean(0)
        if float(torch.linalg.vector_norm(d)) < 1e-6:
            raise ValueError(
                "quaternions: the humerus directions average to zero; no cone axis can be fitted"
            )
        axis = d / torch.linalg.vector_norm(d)
        q0 = quaternion_mean(q)
        x0 = quaternion_apply(q0, ex)
        turn = torch.linalg.cross(x0, axis)
        ang = torch.atan2(torch.linalg.vector_norm(turn), (x0 * axis).sum())
        rv = turn / torch.linalg.vector_norm(turn).clamp_min(1e-12) * ang
        q0 = quaternion_multiply(axis_angle_to_quaternion(rv), q0)
        rel = quaternion_multiply(quaternion_conjugate(q0).expand_as(q), q)
        s, _ = _swing_twist(rel)
        _, vecs = torch.linalg.eigh(s.T @ s / len(s))
        psi = torch.atan2(vecs[1, -1], vecs[0, -1])  # principal axis in the (y, z) plane
        z = torch.zeros((), dtype=torch.float64)
        q0 = quaternion_multiply(q0, torch.stack((torch.cos(psi / 2), torch.sin(psi / 2), z, z)))
        q0 = canonical_quaternion(q0)
        rel = quaternion_multiply(quaternion_conjugate(q0).expand_as(q), q)
        s, t = _swing_twist(rel)
        s_deg, t_deg = torch.rad2deg(s).numpy(), torch.rad2deg(t).numpy()
        a = np.maximum(np.percentile(np.abs(s_deg), high_pct, axis=0), 1e-3)
        r = np.sqrt(((s_deg / a) ** 2).sum(-1))
        a = np.minimum(a * np.percentile(r, high_pct), 179.999)
        tw = _circular_interval(t_deg, low_pct, high_pct)
        return cls(tuple(float(v) for v in q0.tolist()), (float(a[0]), float(a[1])), tw)  # type: ignore[arg-type]

    def _ellipse_radius(self, s_deg: torch.Tensor) -> torch.Tensor:
        a = torch.tensor(self.half_angles_deg, dtype=s_deg.dtype)
        return torch.linalg.vector_norm(s_deg / a, dim=-1)

    def contains(self, q: object) -> torch.Tensor:
        """Whether each ``q (..., 4)`` is inside the cone and the twist interval: bool ``(...)``."""
        s, t = self.swing_twist_deg(q)
        return (self._ellipse_radius(s) <= 1.0 + 1e-9) & _in_circular(t, *self.twist_deg)

    def project(self, q: object) -> torch.Tensor:
        """Scale the swing onto the ellipse and clamp the twist (inside poses unchanged): ``(..., 4)``."""
        q = _quats(q)
        s, t = self.swing_twist_deg(q)
        r = self._ellipse_radius(s)
        s_new = s / r.clamp_min(1.0)[..., None]
        t_new = _clamp_circular(t, *self.twist_deg)
        rel = _from_swing_twist(torch.deg2rad(s_new), torch.deg2rad(t_new))
        out = canonical_quaternion(quaternion_multiply(self._q0().expand_as(rel), rel))
        return torch.where(self.contains(q)[..., None], q, out)

    def penalty_residual(self, q: object, *, check: bool = True) -> torch.Tensor:
        """The norm of the swing and twist excesses, ``(...)``: ``|(e_swing, e_twist)|``.

        ``e_swing = relu(|s| (1 − 1/r))`` with ``r`` the ellipse radius of the swing vector
        ``s``: the swing angle beyond the ellipse along the same swing direction; ``e_twist``
        the twist's excess on the circle. 0 exactly where :meth:`contains` holds (up to its
        tolerance); smooth at the cone's axis (see
        :func:`armtrack.limits.baseline_penalty.swing_twist_residual`).

        Arguments, result and differentiability as :meth:`EulerBox.penalty_residual`.
        """
        t = _penalty_quats(q, check)
        w, x, y, z = self.reference
        a = (math.radians(self.half_angles_deg[0]), math.radians(self.half_angles_deg[1]))
        lo, hi = self.twist_deg
        return swing_twist_residual(t, (w, -x, -y, -z), a, math.radians(lo), math.radians(hi - lo))

    def penalty(self, q: object, *, check: bool = True) -> torch.Tensor:
        """:meth:`penalty_residual` squared, ``(...)``, radians²."""
        return self.penalty_residual(q, check=check) ** 2


# --------------------------------------------------------------------------------------------
def _chord_to_angle(chord: np.ndarray) -> np.ndarray:
    """Euclidean distance between unit 4-vectors → rotation angle (rad)."""
    return 4.0 * np.arcsin(np.clip(np.asarray(chord) / 2.0, 0.0, 1.0))


def _angle_to_chord(angle_rad: float) -> float:
    return 2.0 * math.sin(angle_rad / 4.0)


class NearestNeighbourField:
    """Valid iff the geodesic angle to the nearest recorded sample is at most ``radius_deg``.

    The radius rule (when not given): ``radius_quantile`` (95%) of the samples' distance to
    their ``k``-th nearest neighbour (k = 20) — the radius at which almost every sample has k
    others within reach, so that the union of balls bridges the gaps between neighbouring
    trajectories without covering the unvisited space. The samples are searched with a KD-tree
    on ±q 4-vectors (chord → angle). The clamp moves along the geodesic toward the nearest sample
    until within the radius.

    Args:
        samples: ``(n, 4)`` quaternions.
        radius_deg: the radius in degrees.
    """

    name = "nearest_neighbour"

    def __init__(self, samples: torch.Tensor, radius_deg: float) -> None:
        self.samples = canonical_quaternion(_fit_data(samples))
        if not 0.0 < radius_deg < 180.0:
            raise ValueError(f"radius_deg: expected a value in (0, 180), got {radius_deg}")
        self.radius_deg = float(radius_deg)
        s = self.samples.numpy()
        self._tree = cKDTree(np.concatenate([s, -s]))

    def __repr__(self) -> str:
        return f"NearestNeighbourField(n={len(self.samples)}, radius_deg={self.radius_deg:.3g})"

    @classmethod
    def fit(
        cls,
        quaternions: object,
        radius_deg: float | None = None,
        *,
        k: int = 20,
        radius_quantile: float = 95.0,
    ) -> NearestNeighbourField:
        """Keep the samples; choose the radius by the rule in the class docstring unless given.

        Example:
            >>> from armtrack.limits.synth import SyntheticSubject
            >>> q = SyntheticSubject().sample_valid(500, torch.Generator().manual_seed(0))
            >>> field = NearestNeighbourField.fit(q)
            >>> bool(field.contains(q).all()), bool(field.contains(field.project(-q)).all())
            (True, True)
        """
        q = canonical_quaternion(_fit_data(quaternions))
        if radius_deg is None:
            if not 1 <= k < len(q):
                raise ValueError(f"k: expected 1 <= k < n = {len(q)}, got {k}")
            s = q.numpy()
            tree = cKDTree(np.concatenate([s, -s]))
            chord, _ = tree.query(s, k=k + 1)  # the first hit is the sample itself
            dist = np.degrees(_chord_to_angle(chord[:, k]))
            radius_deg = float(np.percentile(dist, radius_quantile))
        return cls(q, radius_deg)

    def _nearest(self, flat: torch.Tensor, bound: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
        chord, idx = self._tree.query(flat.numpy(), k=1, distance_upper_bound=bound)
        return chord, idx

    def contains(self, q: object) -> torch.Tensor:
        """Whether each ``q (..., 4)`` lies within the radius of a sample: bool ``(...)``."""
        flat, restore = flatten_batch(_quats(q), 1)
        bound = _angle_to_chord(math.radians(self.radius_deg)) * (1.0 + 1e-12)
        chord, _ = self._nearest(flat, bound)
        return restore(torch.as_tensor(np.isfinite(chord)), 0)

    def project(self, q: object) -> torch.Tensor:
        """Move along the geodesic toward the nearest sample until within the radius: ``(..., 4)``."""
        flat, restore = flatten_batch(_quats(q), 1)
        chord, idx = self._nearest(flat)
        ang = torch.as_tensor(_chord_to_angle(chord))
        near = torch.as_tensor(np.concatenate([self.samples.numpy(), -self.samples.numpy()])[idx])
        r = math.radians(self.radius_deg) * (1.0 - 1e-6)
        t = (1.0 - r / ang.clamp_min(1e-300)).clamp(0.0, 1.0)
        out = slerp(flat, near, t)
        out = torch.where((ang <= r)[:, None], flat, out)
        return restore(out, 1)

    def penalty_residual(self, q: object, *, check: bool = True) -> torch.Tensor:
        """``relu(angle to the nearest sample − radius)``, ``(...)``: the geodesic angle outside
        the union of balls.

        The nearest sample is found by the KD-tree on a detached float64 CPU copy (no
        gradient flows through the choice, which changes where two samples are equally near:
        a kink); the angle to it is computed in torch. 0 exactly where :meth:`contains` holds
        (up to its tolerance).

        Arguments, result and differentiability as :meth:`EulerBox.penalty_residual`.
        """
        t = _penalty_quats(q, check)
        flat = t.detach().reshape(-1, 4).to("cpu", torch.float64)
        _, idx = self._tree.query(flat.numpy(), k=1)
        near = self.samples[torch.as_tensor(np.asarray(idx) % len(self.samples))]
        near = near.reshape(t.shape).to(device=t.device, dtype=t.dtype)
        return geodesic_excess(t, near, math.radians(self.radius_deg))

    def penalty(self, q: object, *, check: bool = True) -> torch.Tensor:
        """:meth:`penalty_residual` squared, ``(...)``, radians²."""
        return self.penalty_residual(q, check=check) ** 2
