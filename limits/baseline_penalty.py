"""Differentiable penalty residuals of the baseline limit models (:mod:`armtrack.limits.baselines`).

Pure functions on tensors; the classes in :mod:`armtrack.limits.baselines` call them. Quaternions
are (w, x, y, z), real part first, shape ``(..., 4)``, any float dtype and device (outputs follow
the input); angles are in **radians** here. Every residual is ``>= 0``, exactly 0 inside the
model's valid set, about the angle (radians) by which ``q`` lies outside it, and the same for
``q`` and ``−q``. Each is a homogeneous function of degree 0 in ``q`` (a non-unit ``q`` gets the
answer of ``q / |q|``) and built from ``relu`` of a signed excess, so the penalty (its square) is
C¹ across the boundary (kinks remain outside, where the nearer interval end or the nearest sample
changes). Differentiable by reverse- and forward-mode autograd: no numpy, no
in-place ops, and singular points (Euler gimbal lock, the cone's axis, swing 180°, ``q`` on a
sample) take explicit branches whose values and gradients stay finite.
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "circular_excess",
    "euler_box_residual",
    "euler_zxy_rad",
    "geodesic_excess",
    "interval_excess",
    "safe_norm",
    "swing_twist_residual",
]

_TAU = 2.0 * math.pi
#: A constant quaternion (w, x, y, z) as Python floats.
Quat = tuple[float, ...]


def _multiply(a: torch.Tensor | Quat, b: torch.Tensor | Quat) -> tuple[torch.Tensor, ...]:
    """Hamilton product ``a ⊗ b`` as its four components ``(...)``; either factor may be a
    constant given as four Python floats (no tensor is created for it)."""
    aw, ax, ay, az = a if isinstance(a, tuple) else a.unbind(-1)
    bw, bx, by, bz = b if isinstance(b, tuple) else b.unbind(-1)
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _safe_sqrt(x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """``sqrt(x)`` where ``pos``, else 0, with a finite gradient everywhere (double ``where``)."""
    return torch.where(
        pos, torch.sqrt(torch.where(pos, x, torch.ones_like(x))), torch.zeros_like(x)
    )


def safe_norm(*parts: torch.Tensor) -> torch.Tensor:
    """Euclidean norm ``(...)`` of equally shaped tensors; its gradient at 0 is 0, not NaN."""
    n2 = sum(p * p for p in parts)
    return _safe_sqrt(n2, n2 > 0)  # type: ignore[arg-type]


def circular_excess(a: torch.Tensor, lo: float, width: float) -> torch.Tensor:
    """Angle ``(...)`` (rad) from ``a`` to the circular interval ``[lo, lo + width]`` (rad,
    ``width`` in ``[0, 2π)``), the nearer end on the circle; 0 inside."""
    u = torch.remainder(a - lo, _TAU)  # in [0, 2π): inside iff u <= width
    return torch.relu(torch.minimum(u - width, _TAU - u))


def interval_excess(a: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """Distance ``(...)`` from ``a`` to ``[lo, hi]`` (same units); 0 inside."""
    return torch.relu(torch.maximum(lo - a, a - hi))


def _atan2_gimbal(y: torch.Tensor, x: torch.Tensor, singular: torch.Tensor) -> torch.Tensor:
    """``atan2(y, x)``, with no gradient where ``singular`` (there the angle is undefined and its
    derivative unbounded: 0/0 at ``(0, 0)``)."""
    ys = torch.where(singular, torch.zeros_like(y), y)
    xs = torch.where(singular, torch.ones_like(x), x)
    return torch.where(singular, torch.atan2(y, x).detach(), torch.atan2(ys, xs))


def euler_zxy_rad(q: torch.Tensor, rest_conj: Quat) -> torch.Tensor:
    """Intrinsic Z-X-Y Euler angles ``(..., 3)`` (rad) of ``H = R(q) · R(rest)ᵀ``.

    ``rest_conj`` is the conjugate of the rest orientation's quaternion. The angles are those of
    :meth:`armtrack.limits.baselines.EulerBox.angles_deg` (``H = Rz(a) · Rx(b) · Ry(c)``), but
    ``b`` comes from ``atan2`` (well conditioned at ±90°, where ``asin`` is not), and within
    ``√eps`` of the gimbal lock ``b = ±90°`` — where only ``a ± c`` is defined — ``a`` and ``c``
    keep their values but pass no gradient.
    """
    w, x, y, z = _multiply(q, rest_conj)
    s2 = w * w + x * x + y * y + z * z
    # |p|² · H entries (homogeneous, so the angles do not depend on |q|)
    h01, h11 = 2.0 * (x * y - w * z), w * w - x * x + y * y - z * z
    h20, h22 = 2.0 * (x * z - w * y), w * w - x * x - y * y + z * z
    h21 = 2.0 * (y * z + w * x)
    cb2 = h01 * h01 + h11 * h11  # |p|⁴ cos² b
    singular = cb2 <= torch.finfo(q.dtype).eps * s2 * s2
    b = torch.atan2(h21, torch.sqrt(torch.clamp_min(cb2, torch.finfo(q.dtype).tiny)))
    a = _atan2_gimbal(-h01, h11, singular)
    c = _atan2_gimbal(-h20, h22, singular)
    return torch.stack((a, b, c), dim=-1)


def euler_box_residual(
    q: torch.Tensor, rest_conj: Quat, low_rad: tuple[float, ...], high_rad: tuple[float, ...]
) -> torch.Tensor:
    """``|(e_a, e_b, e_c)|`` ``(...)`` (rad): the Euclidean norm of each Z-X-Y Euler angle's
    excess beyond its interval (``a`` and ``c`` circular, ``b`` linear; see :func:`euler_zxy_rad`)."""
    ang = euler_zxy_rad(q, rest_conj)
    lo, hi = low_rad, high_rad
    return safe_norm(
        circular_excess(ang[..., 0], lo[0], hi[0] - lo[0]),
        interval_excess(ang[..., 1], lo[1], hi[1]),
        circular_excess(ang[..., 2], lo[2], hi[2] - lo[2]),
    )


def swing_twist_residual(
    q: torch.Tensor,
    reference_conj: Quat,
    half_angles_rad: tuple[float, float],
    twist_lo_rad: float,
    twist_width_rad: float,
) -> torch.Tensor:
    """``|(e_swing, e_twist)|`` ``(...)`` (rad) of the elliptical swing cone and twist interval.

    With ``conj(Q0) ⊗ q = swing ⊗ twist`` (twist about local x; ``reference_conj = conj(Q0)``)
    and ``s`` the swing's rotation vector ``(s_y, s_z)``, ``r = |(s_y / A_y, s_z / A_z)|``:
    ``e_swing = relu(|s| (1 − 1/r))``, the swing angle beyond the ellipse along the same swing
    direction (``(r − 1)`` times the boundary's radius there); ``e_twist`` is the twist's
    circular excess. Smooth at the cone's axis ``s = 0`` (a series for ``|s| / sin(|s| / 2)``);
    at swing 180° the twist is undefined and only the values stay finite.
    """
    w, x, y, z = _multiply(reference_conj, q)
    eps = torch.finfo(q.dtype).eps
    n2, m2 = w * w + x * x, y * y + z * z  # cos²(α/2), sin²(α/2) times |q|² (α: swing angle)
    s2 = n2 + m2
    sign = torch.where(w < 0, -1.0, 1.0).to(q.dtype)
    twist = 2.0 * torch.atan2(sign * x, w.abs())
    # cos, sin of half the twist; at swing 180° (w = x = 0) the twist is undefined: take 0
    antipode = n2 <= eps * s2
    n = _safe_sqrt(n2, ~antipode)
    n_safe = torch.where(antipode, torch.ones_like(n), n)
    ct = torch.where(antipode, torch.ones_like(n), w / n_safe)
    st = torch.where(antipode, torch.zeros_like(n), x / n_safe)
    # k = α / sin(α/2) (per |q|), by its series on the cone's axis where 0/0 threatens
    near_axis = m2 <= eps * s2
    m = _safe_sqrt(m2, ~near_axis)
    k_far = 2.0 * torch.atan2(m, n) / torch.where(near_axis, torch.ones_like(m), m)
    k = torch.where(near_axis, 2.0 / n_safe - 2.0 * m2 / (3.0 * n_safe**3), k_far)
    sy, sz = k * (y * ct - z * st), k * (z * ct + y * st)  # the swing's rotation vector (rad)
    r2 = (sy / half_angles_rad[0]) ** 2 + (sz / half_angles_rad[1]) ** 2
    out = r2 > 1.0
    ang = _safe_sqrt(sy * sy + sz * sz, out)
    r = torch.sqrt(torch.where(out, r2, torch.ones_like(r2)))
    e_swing = torch.relu(ang * (1.0 - 1.0 / r))
    return safe_norm(e_swing, circular_excess(twist, twist_lo_rad, twist_width_rad))


def geodesic_excess(q: torch.Tensor, near: torch.Tensor, radius_rad: float) -> torch.Tensor:
    """``relu(angle(q, near) − radius_rad)`` ``(...)`` (rad): the geodesic rotation angle beyond
    a ball around ``near (..., 4)`` (sign-free in both).

    The angle is ``2 atan2(√G, |q·near|)`` with ``G = |q|²|near|² − (q·near)²`` written as the
    sum of the six squared 2×2 minors (no cancellation near ``q = ±near``).
    """
    near = near.to(q)
    outer = q[..., :, None] * near[..., None, :]
    gram = ((outer - outer.transpose(-1, -2)) ** 2).sum((-1, -2)) * 0.5
    dot = (q * near).sum(-1)
    angle = 2.0 * torch.atan2(_safe_sqrt(gram, gram > 0), dot.abs())
    return torch.relu(angle - radius_rad)
