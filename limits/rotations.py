"""Rotation maths on batched tensors.

Convention (everywhere in armtrack): a quaternion is ``(w, x, y, z)``, real part first, shape
``(..., 4)``; rotation matrices are ``(..., 3, 3)`` acting on column vectors (``v' = R @ v``);
axis-angle ("rotation vectors") are ``(..., 3)`` in radians. ``q`` and ``-q`` are the same
rotation (the double cover): every function that returns a rotation-valued quantity agrees for
both, and :func:`canonical_quaternion` picks the representative with ``w >= 0``.

The conversions wrap kornia's (``kornia.geometry.conversions``, which uses the same order) and add
the canonical sign, the checks and the functions kornia does not have (mean, sign-consistent
fields, geodesic angles, uniform sampling, slerp, the shoulder's swing–twist angles).
``matrix_to_quaternion`` computes the paper's
eqs. (1–2) — ``θ = arccos((tr M − 1)/2)``, axis from ``M − Mᵀ``, the identity for ``θ = 0`` — by
Shepperd's branch selection, which equals them where they are well conditioned and stays accurate
near ``θ = 0`` and ``θ = π`` where ``M − Mᵀ`` vanishes.

Example:
    >>> import math
    >>> q = axis_angle_to_quaternion(torch.tensor([0.0, 0.0, math.pi / 2]))
    >>> torch.round(quaternion_apply(q, torch.tensor([1.0, 0.0, 0.0])), decimals=6) + 0.0
    tensor([0., 1., 0.])
"""

from __future__ import annotations

import torch
from kornia.geometry import conversions as _kc

from armtrack.checks import as_float_tensor, check_finite, check_last_dims, check_unit_quaternion

__all__ = [
    "REST_ROTATION",
    "as_unit_quaternion64",
    "axis_angle_to_quaternion",
    "canonical_quaternion",
    "compose_swing_twist",
    "decompose_swing_twist",
    "geodesic_angle",
    "matrix_to_quaternion",
    "quaternion_angle",
    "quaternion_apply",
    "quaternion_conjugate",
    "quaternion_mean",
    "quaternion_multiply",
    "quaternion_to_axis_angle",
    "quaternion_to_matrix",
    "random_quaternion",
    "sign_consistent",
    "slerp",
]


def _quat(q: object, name: str = "q") -> torch.Tensor:
    t = as_float_tensor(q, name)
    check_last_dims(t, name, (4,), "quaternions (w, x, y, z)")
    return t


def canonical_quaternion(q: torch.Tensor) -> torch.Tensor:
    """Return ``q`` or ``-q``, whichever has ``w >= 0`` (ties at ``w = 0`` broken by x, y, z).

    Args:
        q: quaternions ``(..., 4)``, (w, x, y, z).

    Returns:
        Quaternions ``(..., 4)`` representing the same rotations, on the ``w >= 0`` hemisphere.
    """
    q = _quat(q)
    # First non-zero component decides the sign, so that w = 0 is handled deterministically.
    sign = torch.ones_like(q[..., 0])
    decided = torch.zeros_like(sign, dtype=torch.bool)
    for i in range(4):
        c = q[..., i]
        here = (~decided) & (c != 0)
        sign = torch.where(here & (c < 0), -torch.ones_like(sign), sign)
        decided = decided | here
    return q * sign.unsqueeze(-1)


def quaternion_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a ⊗ b`` of (w, x, y, z) quaternions, broadcasting over ``...``.

    The rotation of ``a ⊗ b`` applies ``b`` first, then ``a``.
    """
    a, b = _quat(a, "a"), _quat(b, "b")
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        dim=-1,
    )


def quaternion_conjugate(q: torch.Tensor) -> torch.Tensor:
    """Conjugate ``(w, -x, -y, -z)``: the inverse rotation of a unit quaternion."""
    q = _quat(q)
    return q * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=q.dtype, device=q.device)


def quaternion_apply(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors ``v (..., 3)`` by unit quaternions ``q (..., 4)`` (broadcasting)."""
    q = _quat(q)
    v = as_float_tensor(v, "v")
    check_last_dims(v, "v", (3,), "3-D vectors")
    w, u = q[..., :1], q[..., 1:]
    u, v = torch.broadcast_tensors(u, v)
    t = 2.0 * torch.linalg.cross(u, v, dim=-1)
    return v + w * t + torch.linalg.cross(u, t, dim=-1)


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``(..., 4)`` (w, x, y, z) → rotation matrices ``(..., 3, 3)``."""
    q = _quat(q)
    if q.ndim == 1:
        return _kc.quaternion_to_rotation_matrix(q[None])[0]
    flat = q.reshape(-1, 4)
    return _kc.quaternion_to_rotation_matrix(flat).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quaternion(m: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` → unit quaternions ``(..., 4)`` (w, x, y, z), ``w >= 0``.

    Args:
        m: proper rotation matrices (column-vector convention), float32 or float64.

    Returns:
        Canonical unit quaternions, real part first.

    Raises:
        ValueError: wrong shape or NaN entries.

    Example:
        >>> matrix_to_quaternion(torch.eye(3))
        tensor([1., 0., 0., 0.])
    """
    m = as_float_tensor(m, "m")
    check_last_dims(m, "m", (3, 3), "rotation matrices")
    check_finite(m, "m")
    flat = m.reshape(-1, 3, 3)
    eps = torch.finfo(m.dtype).eps
    q = _kc.rotation_matrix_to_quaternion(flat, eps=eps)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return canonical_quaternion(q.reshape(*m.shape[:-2], 4))


def axis_angle_to_quaternion(rotvec: torch.Tensor) -> torch.Tensor:
    """Rotation vectors ``(..., 3)`` (axis × angle, radians) → unit quaternions ``(..., 4)``.

    Smooth at the zero rotation (value and gradient).
    """
    r = as_float_tensor(rotvec, "rotvec")
    check_last_dims(r, "rotvec", (3,), "rotation vectors in radians")
    flat = r.reshape(-1, 3)
    return _kc.axis_angle_to_quaternion(flat).reshape(*r.shape[:-1], 4)


def quaternion_to_axis_angle(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``(..., 4)`` → rotation vectors ``(..., 3)`` with angle in ``[0, π]``.

    ``q`` and ``-q`` give the same rotation vector (the canonical sign is taken first).
    """
    q = canonical_quaternion(q)
    flat = q.reshape(-1, 4)
    return _kc.quaternion_to_axis_angle(flat).reshape(*q.shape[:-1], 3)


def quaternion_angle(q: torch.Tensor) -> torch.Tensor:
    """Rotation angle in radians, ``[0, π]``, of quaternions ``(..., 4)``; same for ``q`` and ``-q``."""
    q = _quat(q)
    return 2.0 * torch.atan2(torch.linalg.vector_norm(q[..., 1:], dim=-1), q[..., 0].abs())


def geodesic_angle(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Angle in radians of the rotation that takes ``a`` to ``b`` (the geodesic distance on SO(3)).

    Args:
        a, b: unit quaternions ``(..., 4)``, broadcastable; sign-invariant in both.

    Returns:
        Angles ``(...)`` in ``[0, π]``.
    """
    return quaternion_angle(quaternion_multiply(quaternion_conjugate(a), b))


def random_quaternion(
    *shape: int,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Quaternions ``(*shape, 4)`` uniformly distributed over SO(3) (Haar measure), ``w >= 0``.

    Normalised 4-D Gaussian samples are uniform on S³, hence uniform rotations.

    Example:
        >>> random_quaternion(2, 3, generator=torch.Generator().manual_seed(0)).shape
        torch.Size([2, 3, 4])
    """
    g = torch.randn(*shape, 4, generator=generator, dtype=torch.float64)
    g = g / torch.linalg.vector_norm(g, dim=-1, keepdim=True).clamp_min(1e-12)
    return canonical_quaternion(g).to(dtype=dtype, device=device)


def quaternion_mean(q: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """Chordal L2 mean of rotations (Markley et al. 2007): the top eigenvector of ``Σ w q qᵀ``.

    Args:
        q: unit quaternions ``(..., N, 4)``; signs may be mixed (the mean is sign-invariant).
        weights: optional non-negative weights ``(..., N)``.

    Returns:
        The mean rotation ``(..., 4)``, canonical sign.
    """
    q = _quat(q)
    if q.ndim < 2 or q.shape[-2] == 0:
        raise ValueError(f"q: expected shape (..., N, 4) with N >= 1, got {tuple(q.shape)}")
    w = torch.ones_like(q[..., 0]) if weights is None else as_float_tensor(weights, "weights").to(q)
    m = torch.einsum("...n,...ni,...nj->...ij", w, q, q)
    _, vecs = torch.linalg.eigh(m.double())
    return canonical_quaternion(vecs[..., :, -1].to(q.dtype))


def sign_consistent(
    q: torch.Tensor, reference: torch.Tensor | None = None, *, sequence: bool = False
) -> torch.Tensor:
    """Choose signs so that the quaternion field is continuous (neighbours have positive dots).

    Args:
        q: unit quaternions ``(..., N, 4)``.
        reference: ``(..., 4)``; each ``q`` is flipped to the hemisphere of ``reference``
            (default: their chordal mean). Used for clouds of samples.
        sequence: instead, walk along ``N`` and flip each sample to agree with its predecessor
            (for time series; the first sample keeps ``w >= 0``).

    Returns:
        ``(..., N, 4)``, each row ``±q``.
    """
    q = _quat(q)
    if sequence:
        q = canonical_quaternion(q)
        dots = (q[..., 1:, :] * q[..., :-1, :]).sum(-1)
        flips = torch.cumprod(torch.where(dots < 0, -1.0, 1.0).to(q.dtype), dim=-1)
        signs = torch.cat([torch.ones_like(q[..., :1, 0]), flips], dim=-1)
        return q * signs.unsqueeze(-1)
    ref = quaternion_mean(q) if reference is None else _quat(reference, "reference")
    dots = (q * ref.unsqueeze(-2)).sum(-1, keepdim=True)
    return torch.where(dots < 0, -q, q)


def slerp(q0: torch.Tensor, q1: torch.Tensor, t: torch.Tensor | float) -> torch.Tensor:
    """Spherical linear interpolation along the shorter arc, ``t`` in ``[0, 1]`` (broadcasting)."""
    q0, q1 = _quat(q0, "q0"), _quat(q1, "q1")
    t = torch.as_tensor(t, dtype=q0.dtype, device=q0.device)
    dot = (q0 * q1).sum(-1, keepdim=True)
    q1 = torch.where(dot < 0, -q1, q1)
    dot = dot.abs().clamp(max=1.0)
    theta = torch.acos(dot)
    s = torch.sin(theta)
    small = s < 1e-6
    tt = t.unsqueeze(-1) if t.ndim else t
    a = torch.where(small, 1 - tt, torch.sin((1 - tt) * theta) / torch.where(small, 1.0, s))
    b = torch.where(small, tt, torch.sin(tt * theta) / torch.where(small, 1.0, s))
    out = a * q0 + b * q1
    return out / torch.linalg.vector_norm(out, dim=-1, keepdim=True)


# -------------------------------------------------------------------------------- swing and twist

#: Shoulder rotation with the arm hanging and the forearm pointing forward (right arm, ISB thorax
#: axes X forward, Y up, Z right): columns ``a1 = −Y`` (upper arm), ``a2 = Z`` (elbow hinge axis),
#: ``a3 = a1 × a2 = −X``. Also :data:`armtrack.limits.frames.REST_ROTATION` (the same tensor).
REST_ROTATION = torch.tensor(
    [[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64
)
_REST_Q = matrix_to_quaternion(REST_ROTATION)


def _swing_quaternion(th: torch.Tensor, ph: torch.Tensor) -> torch.Tensor:
    """The swing ``S(θ, φ)`` ``(..., 4)``: angle ``θ`` about ``(−cos φ, 0, sin φ)`` (radians)."""
    s, z = torch.sin(0.5 * th), torch.zeros_like(th)
    return torch.stack((torch.cos(0.5 * th), -torch.cos(ph) * s, z, torch.sin(ph) * s), dim=-1)


def compose_swing_twist(
    elevation_deg: torch.Tensor, plane_deg: torch.Tensor, twist_deg: torch.Tensor
) -> torch.Tensor:
    """Shoulder rotations ``R = S(θ, φ) · REST_ROTATION · Rx(τ)`` as quaternions (w, x, y, z).

    The convention (ISB thorax axes X forward, Y up, Z right; humerus direction ``d = R[:, 0]``):
    the elevation ``θ`` is the angle between ``d`` and ``−Y`` (arm hanging); the plane of
    elevation ``φ = atan2(d·X, d·Z)`` is 0° for abduction (lateral, +Z), +90° for flexion
    (forward), ±180° across the body, −90° for extension; the swing ``S`` is the minimal rotation
    taking ``−Y`` to ``d``; the twist ``τ`` turns about the humerus (local x), ``τ > 0`` external
    rotation. Inverse: :func:`decompose_swing_twist`.

    Args:
        elevation_deg: ``θ (...)`` in degrees.
        plane_deg: ``φ (...)`` in degrees.
        twist_deg: ``τ (...)`` in degrees (broadcast together with the others).

    Returns:
        Canonical unit quaternions ``(..., 4)`` (w, x, y, z), ``w >= 0``, float64.

    Example:
        >>> q = compose_swing_twist(torch.tensor(0.0), torch.tensor(0.0), torch.tensor(0.0))
        >>> bool(torch.allclose(quaternion_to_matrix(q), REST_ROTATION))
        True
    """
    th, ph, tw = (
        torch.deg2rad(torch.as_tensor(v, dtype=torch.float64))
        for v in (elevation_deg, plane_deg, twist_deg)
    )
    th, ph, tw = torch.broadcast_tensors(th, ph, tw)
    z = torch.zeros_like(th)
    q_swing = _swing_quaternion(th, ph)
    q_twist = torch.stack((torch.cos(0.5 * tw), torch.sin(0.5 * tw), z, z), dim=-1)
    q = quaternion_multiply(quaternion_multiply(q_swing, _REST_Q.expand_as(q_swing)), q_twist)
    return canonical_quaternion(q)


def as_unit_quaternion64(q: object, name: str = "q") -> torch.Tensor:
    """Unit quaternions ``(..., 4)`` (w, x, y, z) or rotation matrices ``(..., 3, 3)`` → unit
    quaternions ``(..., 4)``, float64, renormalised.

    Raises:
        ValueError: another shape, or quaternions whose norm is not close to 1.
    """
    t = as_float_tensor(q, name, dtype=torch.float64)
    if t.ndim >= 2 and tuple(t.shape[-2:]) == (3, 3):
        return matrix_to_quaternion(t)
    if t.ndim < 1 or t.shape[-1] != 4:
        raise ValueError(
            f"{name}: expected quaternions (..., 4) as (w, x, y, z) or rotation matrices (..., 3, 3), "
            f"got shape {tuple(t.shape)}"
        )
    t = check_unit_quaternion(t, name)
    return t / torch.linalg.vector_norm(t, dim=-1, keepdim=True)


def decompose_swing_twist(q: object) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Elevation, plane of elevation and twist, each ``(...)`` in degrees, of shoulder rotations.

    The inverse of :func:`compose_swing_twist` (whose docstring states the convention). At
    ``θ = 180°`` the plane is undefined (it comes from ``atan2`` of tiny numbers; values stay
    finite).

    Args:
        q: unit quaternions ``(..., 4)`` (w, x, y, z) or rotation matrices ``(..., 3, 3)``,
            float32 or float64; ``q`` and ``−q`` give the same result.

    Returns:
        ``(elevation_deg in [0, 180], plane_deg in (−180, 180], twist_deg in [−180, 180])``,
        float64.

    Example:
        >>> q = compose_swing_twist(torch.tensor(90.0), torch.tensor(0.0), torch.tensor(30.0))
        >>> [round(float(v), 6) + 0.0 for v in decompose_swing_twist(q)]
        [90.0, 0.0, 30.0]
    """
    q = as_unit_quaternion64(q)
    ex = torch.tensor([1.0, 0.0, 0.0], dtype=q.dtype).expand(*q.shape[:-1], 3)
    d = quaternion_apply(q, ex)
    th = torch.atan2(torch.hypot(d[..., 0], d[..., 2]), -d[..., 1])
    ph = torch.atan2(d[..., 0], d[..., 2])
    q_swing = _swing_quaternion(th, ph)
    base = quaternion_multiply(q_swing, _REST_Q.expand_as(q_swing))
    q_tw = quaternion_multiply(quaternion_conjugate(base), q)
    sign = torch.where(q_tw[..., 0] < 0, -1.0, 1.0).to(q.dtype)
    tw = 2.0 * torch.atan2(sign * q_tw[..., 1], q_tw[..., 0].abs())
    return torch.rad2deg(th), torch.rad2deg(ph), torch.rad2deg(tw)
