"""The synthetic right shoulder: a known range of motion in swing/twist terms.

Conventions (those of :mod:`armtrack.limits.frames`): the reference is the ISB thorax frame (X forward,
Y up, Z right); ``R`` is the shoulder frame in the thorax (columns ``a1`` upper arm
shoulder → elbow, ``a2`` elbow hinge axis, ``a3 = a1 × a2``); quaternions are (w, x, y, z),
real part first, shape ``(..., 4)``; angles are in degrees unless a name ends in ``_rad``.

Swing and twist
---------------
(:func:`armtrack.limits.rotations.compose_swing_twist` and ``decompose_swing_twist``.) The humerus
direction is ``d = R[:, 0]``.

* **elevation** ``θ`` — the angle between ``d`` and ``−Y`` (arm hanging), in ``[0°, 180°]``;
* **plane of elevation** ``φ = atan2(d·X, d·Z)`` — 0° abduction (lateral, +Z), +90° flexion
  (forward), ±180° cross-body adduction, −90° extension (backward);
* **swing** ``S`` — the minimal rotation taking ``−Y`` to ``d`` (axis ``(−cos φ, 0, sin φ)``,
  angle ``θ``);
* **twist** ``τ`` — defined by ``R = S · REST_ROTATION · Rx(τ)`` with ``Rx`` a rotation about the
  humerus (local x). ``τ > 0`` is external rotation: at rest the forearm turns from forward
  toward lateral. At ``θ → 180°`` the swing axis is undefined; the plane then comes from
  ``atan2`` of tiny numbers, values stay finite, and the region is invalid anyway.

The valid set
-------------
``q`` is valid iff ``θ ≤ θ_max(φ)`` and ``τ_lo ≤ τ ≤ τ_hi`` with ``τ_lo/hi = c(θ, φ) ∓ h(θ, φ)``:

* ``θ_max(φ)`` — the trigonometric polynomial (degree 4, no ``sin 4φ`` term) through eight knots
  at φ = 0°, 45°, …, 315° (:class:`SubjectROM`'s ``elevation_max_*`` fields);
* twist centre ``c`` and half-width ``h`` — quadratics in ``cos θ`` through knots at the side
  (θ = 0°), at 90° abduction and overhead (θ = 180°), plus a term linear in ``d·X`` (the forward
  component of the humerus). Both are smooth functions of ``d`` on the whole sphere. ``h < 90°``
  everywhere, so a valid pose turned 180° about the humerus is always invalid.

The default subject is calibrated on published normal ranges (Norkin & White; Vairo et al. 2012;
Chang et al. 2005): arm at the side ER 80°, IR 70°; at 90° abduction ER 100°, IR 55° (total
155°); at 170° abduction a total of about 68°; flexion and abduction about 170°, extension 60°,
cross-body adduction limited by the trunk (45° at φ = 180°).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import torch
from pydantic import model_validator
from pydantic.dataclasses import dataclass

from armtrack.checks import flatten_batch
from armtrack.config import STRICT
from armtrack.limits.rotations import (
    as_unit_quaternion64,
    compose_swing_twist,
    decompose_swing_twist,
    geodesic_angle,
    random_quaternion,
)

__all__ = ["SubjectROM", "SyntheticSubject"]

#: Planes of elevation (degrees) of the eight ``elevation_max_*`` knots, in field order.
KNOT_PLANES_DEG = (0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0)
_KNOT_FIELDS = (
    "elevation_max_abduction_deg",
    "elevation_max_anterolateral_deg",
    "elevation_max_flexion_deg",
    "elevation_max_anteromedial_deg",
    "elevation_max_cross_body_deg",
    "elevation_max_posteromedial_deg",
    "elevation_max_extension_deg",
    "elevation_max_posterolateral_deg",
)
#: Human variability (1 standard deviation, degrees) used by :meth:`SubjectROM.perturbed`.
_SIGMA_DEG = {
    **dict.fromkeys(_KNOT_FIELDS, 5.0),
    "twist_centre_side_deg": 5.0,
    "twist_centre_abducted_deg": 5.0,
    "twist_centre_overhead_deg": 5.0,
    "twist_centre_forward_deg": 3.0,
    "twist_half_side_deg": 4.0,
    "twist_half_abducted_deg": 4.0,
    "twist_half_overhead_deg": 3.0,
    "twist_half_forward_deg": 2.0,
}


def _elevation_coefficients(knots_deg: np.ndarray) -> np.ndarray:
    """Coefficients ``(a0, a1, b1, a2, b2, a3, b3, a4)`` of the interpolating trig polynomial."""
    phi = np.deg2rad(np.asarray(KNOT_PLANES_DEG))
    f = np.asarray(knots_deg, dtype=np.float64)
    c = [f.mean()]
    for k in (1, 2, 3):
        c += [2.0 / 8.0 * (f * np.cos(k * phi)).sum(), 2.0 / 8.0 * (f * np.sin(k * phi)).sum()]
    c.append(1.0 / 8.0 * (f * np.cos(4 * phi)).sum())
    return np.asarray(c)


def _quadratic_in_cos(side: float, mid: float, top: float) -> tuple[float, float, float]:
    """``(p0, p1, p2)`` with ``p(c) = p0 + p1 c + p2 c²`` through (1, side), (0, mid), (−1, top)."""
    return mid, 0.5 * (side - top), 0.5 * (side + top) - mid


@dataclass(config=STRICT)
class SubjectROM:
    """Range of motion of a synthetic right shoulder, in degrees (see :mod:`armtrack.limits.synth.subject`).

    Example:
        >>> rom = SubjectROM()
        >>> round(rom.elevation_max_flexion_deg)
        168
        >>> other = rom.perturbed(seed=1)
        >>> other.name, other == rom
        ('default-perturbed-1', False)
    """

    name: str = "default"
    """A label for the subject (kept in the files written for it)."""
    elevation_max_abduction_deg: float = 170.0
    """Maximum elevation in the plane φ = 0° (abduction, lateral)."""
    elevation_max_anterolateral_deg: float = 172.0
    """Maximum elevation at φ = 45° (scaption, between abduction and flexion)."""
    elevation_max_flexion_deg: float = 168.0
    """Maximum elevation at φ = 90° (forward flexion)."""
    elevation_max_anteromedial_deg: float = 125.0
    """Maximum elevation at φ = 135° (forward and across the chest)."""
    elevation_max_cross_body_deg: float = 45.0
    """Maximum elevation at φ = ±180° (adduction across the body, limited by the trunk)."""
    elevation_max_posteromedial_deg: float = 40.0
    """Maximum elevation at φ = −135° (behind the back)."""
    elevation_max_extension_deg: float = 60.0
    """Maximum elevation at φ = −90° (extension, backward)."""
    elevation_max_posterolateral_deg: float = 115.0
    """Maximum elevation at φ = −45° (backward and lateral)."""
    twist_centre_side_deg: float = 5.0
    """Centre of the twist interval with the arm at the side (θ = 0°); ER − IR = 2 × this."""
    twist_centre_abducted_deg: float = 22.5
    """Centre of the twist interval at 90° abduction (θ = 90°, φ = 0°)."""
    twist_centre_overhead_deg: float = 30.0
    """Centre of the twist interval extrapolated to θ = 180°."""
    twist_centre_forward_deg: float = -10.0
    """Added to the centre times the forward component ``d·X`` of the humerus (flexion)."""
    twist_half_side_deg: float = 75.0
    """Half-width of the twist interval at the side (ER + IR = 2 × this: 150°)."""
    twist_half_abducted_deg: float = 77.5
    """Half-width at 90° abduction (total 155°: ER 100°, IR 55°)."""
    twist_half_overhead_deg: float = 33.0
    """Half-width extrapolated to θ = 180° (about 68° of total rotation at 170° abduction)."""
    twist_half_forward_deg: float = -5.0
    """Added to the half-width times the forward component ``d·X`` of the humerus."""

    @model_validator(mode="after")
    def _check_ranges(self) -> SubjectROM:
        phi = np.linspace(-math.pi, math.pi, 721)
        tmax = _theta_max_np(self, phi)
        if tmax.max() > 178.0 or tmax.min() < 10.0:
            raise ValueError(
                f"elevation_max_*: the interpolated limit must stay within [10°, 178°], got "
                f"[{tmax.min():.1f}°, {tmax.max():.1f}°]; move the knots toward their neighbours"
            )
        th, ph = np.meshgrid(np.deg2rad(np.linspace(0, 180, 91)), phi, indexing="ij")
        c, h = _twist_np(self, th, ph)
        if h.min() < 2.0 or h.max() >= 89.5 or (np.abs(c) + h).max() >= 179.0:
            raise ValueError(
                "twist_*: the half-width must stay in [2°, 89.5°) and |centre| + half-width below "
                f"179° for every swing, got half-width [{h.min():.1f}°, {h.max():.1f}°], "
                f"|centre| + half-width up to {(np.abs(c) + h).max():.1f}°"
            )
        return self

    def perturbed(self, seed: int, scale: float = 1.0) -> SubjectROM:
        """Another subject of this kind: every parameter jittered by human variability.

        Each parameter moves by a Gaussian of about 5° (elevation knots, twist centres), 4°
        (twist half-widths) or 2–3° (the forward terms) standard deviation, times ``scale``;
        draws that break the validity rules are redrawn.

        Args:
            seed: the random seed (the same seed gives the same subject).
            scale: multiplies every standard deviation (0 returns an equal copy).

        Returns:
            A new :class:`SubjectROM` named ``"<name>-perturbed-<seed>"``.

        Raises:
            ValueError: ``scale`` negative or so large that no valid subject was drawn.
        """
        if not scale >= 0.0:
            raise ValueError(f"scale: expected a non-negative number, got {scale}")
        rng = np.random.default_rng(seed)
        base = dataclasses.asdict(self)
        for _ in range(100):
            values = dict(base, name=f"{self.name}-perturbed-{seed}")
            for key, sigma in _SIGMA_DEG.items():
                values[key] = float(round(base[key] + scale * sigma * rng.standard_normal(), 3))
            try:
                return SubjectROM(**values)
            except ValueError:
                continue
        raise ValueError(
            f"scale: no valid subject found in 100 draws at scale {scale}; use a smaller scale"
        )


def _theta_max_np(rom: SubjectROM, phi_rad: np.ndarray) -> np.ndarray:
    c = _elevation_coefficients(np.array([getattr(rom, k) for k in _KNOT_FIELDS]))
    out = np.full_like(phi_rad, c[0])
    for k in (1, 2, 3):
        out += c[2 * k - 1] * np.cos(k * phi_rad) + c[2 * k] * np.sin(k * phi_rad)
    return out + c[7] * np.cos(4 * phi_rad)


def _twist_np(
    rom: SubjectROM, theta_rad: np.ndarray, phi_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    ct, dx = np.cos(theta_rad), np.sin(theta_rad) * np.sin(phi_rad)
    pc = _quadratic_in_cos(
        rom.twist_centre_side_deg, rom.twist_centre_abducted_deg, rom.twist_centre_overhead_deg
    )
    ph = _quadratic_in_cos(
        rom.twist_half_side_deg, rom.twist_half_abducted_deg, rom.twist_half_overhead_deg
    )
    c = pc[0] + pc[1] * ct + pc[2] * ct**2 + rom.twist_centre_forward_deg * dx
    h = ph[0] + ph[1] * ct + ph[2] * ct**2 + rom.twist_half_forward_deg * dx
    return c, h


class SyntheticSubject:
    """The ground-truth shoulder: membership, margins, sampling, nearest valid orientation.

    All queries take unit quaternions ``(..., 4)`` (w, x, y, z) or rotation matrices
    ``(..., 3, 3)`` and answer the same for ``q`` and ``−q``. Computation is float64.

    Args:
        rom: the range of motion (default: :class:`SubjectROM`'s defaults).

    Example:
        >>> subject = SyntheticSubject()
        >>> q = compose_swing_twist(torch.tensor([0.0, 0.0]), torch.tensor([0.0, 0.0]), torch.tensor([0.0, 170.0]))
        >>> subject.contains(q).tolist(), subject.contains(-q).tolist()
        ([True, False], [True, False])
    """

    #: Spacing (degrees) of the boundary sample bank used for nearest-valid queries.
    bank_spacing_deg = 3.5
    #: How far inside the boundary (degrees) the nearest-valid points are placed.
    inset_deg = 1e-6

    def __init__(self, rom: SubjectROM | None = None) -> None:
        self.rom = SubjectROM() if rom is None else rom
        if not isinstance(self.rom, SubjectROM):
            raise TypeError(f"rom: expected a SubjectROM, got {type(self.rom).__name__}")
        co = _elevation_coefficients(np.array([getattr(self.rom, k) for k in _KNOT_FIELDS]))
        self._coef = torch.tensor(co, dtype=torch.float64)
        r = self.rom
        self._pc = _quadratic_in_cos(
            r.twist_centre_side_deg, r.twist_centre_abducted_deg, r.twist_centre_overhead_deg
        )
        self._ph = _quadratic_in_cos(
            r.twist_half_side_deg, r.twist_half_abducted_deg, r.twist_half_overhead_deg
        )
        self._banks: list[tuple[torch.Tensor, torch.Tensor]] | None = None

    name = "truth"

    def __repr__(self) -> str:
        return f"SyntheticSubject(rom={self.rom!r})"

    # ----- the limit functions ---------------------------------------------------------------
    def elevation_max_deg(self, plane_deg: torch.Tensor) -> torch.Tensor:
        """``θ_max(φ)`` in degrees for planes ``(...)`` in degrees."""
        ph = torch.deg2rad(torch.as_tensor(plane_deg, dtype=torch.float64))
        c = self._coef.tolist()
        c1, s1 = torch.cos(ph), torch.sin(ph)
        c2, s2 = c1 * c1 - s1 * s1, 2.0 * s1 * c1
        c3, s3 = c2 * c1 - s2 * s1, s2 * c1 + c2 * s1
        c4 = c2 * c2 - s2 * s2
        return (
            c[0] + c[1] * c1 + c[2] * s1 + c[3] * c2 + c[4] * s2 + c[5] * c3 + c[6] * s3 + c[7] * c4
        )

    def twist_limits_deg(
        self, elevation_deg: torch.Tensor, plane_deg: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(τ_lo, τ_hi)`` in degrees for swings ``(...)`` given as elevation and plane in degrees."""
        th = torch.deg2rad(torch.as_tensor(elevation_deg, dtype=torch.float64))
        ph = torch.deg2rad(torch.as_tensor(plane_deg, dtype=torch.float64))
        ct, dx = torch.cos(th), torch.sin(th) * torch.sin(ph)
        pc, pw = self._pc, self._ph
        c = pc[0] + pc[1] * ct + pc[2] * ct**2 + self.rom.twist_centre_forward_deg * dx
        h = pw[0] + pw[1] * ct + pw[2] * ct**2 + self.rom.twist_half_forward_deg * dx
        return c - h, c + h

    # ----- queries ---------------------------------------------------------------------------
    def swing_twist_deg(self, q: object) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(elevation, plane, twist)`` in degrees, each ``(...)``; see :func:`decompose_swing_twist`."""
        return decompose_swing_twist(q)

    def contains(self, q: object) -> torch.Tensor:
        """Whether each orientation ``(..., 4)`` or ``(..., 3, 3)`` is valid: bool ``(...)``."""
        th, ph, tw = decompose_swing_twist(q)
        lo, hi = self.twist_limits_deg(th, ph)
        return (th <= self.elevation_max_deg(ph)) & (tw >= lo) & (tw <= hi)

    def margin_deg(self, q: object) -> torch.Tensor:
        """Signed distance to the boundary in swing/twist terms (degrees), ``(...)``; > 0 inside.

        Inside it is the smallest of ``θ_max − θ``, ``τ − τ_lo``, ``τ_hi − τ``; outside it is
        minus the root-sum-square of the violated ones. A cheap proxy for
        :meth:`boundary_distance_deg` (which is the true geodesic distance).
        """
        th, ph, tw = decompose_swing_twist(q)
        lo, hi = self.twist_limits_deg(th, ph)
        m = torch.stack((self.elevation_max_deg(ph) - th, tw - lo, hi - tw), dim=-1)
        inside = m.amin(-1)
        outside = -torch.linalg.vector_norm(m.clamp(max=0.0), dim=-1)
        return torch.where(inside >= 0, inside, outside)

    def sample_valid(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` valid orientations ``(n, 4)`` float64, uniform over the valid set (Haar measure).

        Rejection sampling from :func:`armtrack.limits.rotations.random_quaternion`.
        """
        if not isinstance(n, int) or n < 0:
            raise ValueError(f"n: expected a non-negative integer, got {n!r}")
        out, have = [], 0
        while have < n:
            cand = random_quaternion(
                max(4 * (n - have), 1024), generator=generator, dtype=torch.float64
            )
            keep = cand[self.contains(cand)]
            out.append(keep)
            have += len(keep)
        return torch.cat(out)[:n] if out else torch.zeros(0, 4, dtype=torch.float64)

    # ----- the boundary and the nearest valid orientation ------------------------------------
    def _face(self, k: int, u: torch.Tensor) -> torch.Tensor:
        """Boundary points of face ``k`` for parameters ``u (..., 2)`` (clamped to the face).

        Face 0, the elevation limit: ``u = (φ, s)``, ``θ = θ_max(φ)``, ``τ = τ_lo + s (τ_hi − τ_lo)``
        with ``s`` in [0, 1]. Faces 1 and 2, the twist limits ``τ_lo`` / ``τ_hi``: ``u = (p, r) =
        θ (sin φ, cos φ)`` (a chart smooth at the hanging arm), radius clamped to ``θ_max(φ)``.
        All points are moved :attr:`inset_deg` inside.
        """
        e = self.inset_deg
        if k == 0:
            ph, s = u[..., 0], u[..., 1].clamp(0.0, 1.0)
            th = self.elevation_max_deg(ph) - e
            lo, hi = self.twist_limits_deg(th, ph)
            tw = lo + e + s * (hi - lo - 2 * e)
        else:
            th = torch.hypot(u[..., 0], u[..., 1])
            ph = torch.rad2deg(torch.atan2(u[..., 0], u[..., 1]))
            th = torch.minimum(th, self.elevation_max_deg(ph) - e)
            lo, hi = self.twist_limits_deg(th, ph)
            tw = lo + e if k == 1 else hi - e
        return compose_swing_twist(th, ph, tw)

    def _face_scale(self, k: int, u: torch.Tensor) -> torch.Tensor:
        """Parameter change per degree of motion on face ``k``, ``(..., 2)``."""
        if k == 0:
            th = torch.deg2rad(self.elevation_max_deg(u[..., 0]))
            lo, hi = self.twist_limits_deg(torch.rad2deg(th), u[..., 0])
            return torch.stack((1.0 / torch.sin(th).clamp_min(0.1), 1.0 / (hi - lo)), dim=-1)
        return torch.ones_like(u)

    def _build_banks(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        h = self.bank_spacing_deg
        banks = []
        # Face 0: φ every h/sin(θ_max) at most, s every h / width.
        ph = torch.arange(-180.0, 180.0, h, dtype=torch.float64)
        s = torch.linspace(0.0, 1.0, math.ceil(160.0 / h) + 1, dtype=torch.float64)
        u0 = torch.stack(torch.meshgrid(ph, s, indexing="ij"), dim=-1).reshape(-1, 2)
        grids = [u0]
        r = torch.arange(-180.0, 180.0 + h, h, dtype=torch.float64)
        uu = torch.stack(torch.meshgrid(r, r, indexing="ij"), dim=-1).reshape(-1, 2)
        th = torch.hypot(uu[:, 0], uu[:, 1])
        phd = torch.rad2deg(torch.atan2(uu[:, 0], uu[:, 1]))
        uu = uu[th <= self.elevation_max_deg(phd) + h]
        grids += [uu, uu]
        for k, u in enumerate(grids):
            banks.append((self._face(k, u), u))
        return banks

    def _clamp_params(self, k: int, u: torch.Tensor) -> torch.Tensor:
        if k == 0:
            return torch.stack((u[..., 0], u[..., 1].clamp(0.0, 1.0)), dim=-1)
        th = torch.hypot(u[..., 0], u[..., 1])
        ph = torch.rad2deg(torch.atan2(u[..., 0], u[..., 1]))
        lim = self.elevation_max_deg(ph) - self.inset_deg
        return u * (torch.minimum(th, lim) / th.clamp_min(1e-12))[..., None]

    def _refine(
        self, k: int, q: torch.Tensor, u: torch.Tensor, iters: int = 5
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Levenberg–Marquardt on the chordal residual ``q − b(u)`` over face ``k``'s parameters."""

        def aligned(uu: torch.Tensor) -> torch.Tensor:
            b = self._face(k, uu)
            return torch.where(((b * q).sum(-1, keepdim=True) < 0), -b, b)

        b0 = aligned(u)
        err = ((q - b0) ** 2).sum(-1)
        lam = torch.full_like(err, 1e-6)
        for _ in range(iters):
            h = 1e-5 / self._face_scale(k, u).reciprocal()
            cols = []
            for j in range(2):
                du = torch.zeros_like(u)
                du[:, j] = h[:, j]
                cols.append((aligned(u + du) - b0) / h[:, j : j + 1])
            c0, c1 = cols
            res = q - b0
            # (JᵀJ + λ diag(JᵀJ)) δ = Jᵀr with J = [c0 c1] (n, 4, 2), solved in closed form
            a11 = (c0 * c0).sum(-1) * (1.0 + lam) + 1e-30
            a22 = (c1 * c1).sum(-1) * (1.0 + lam) + 1e-30
            a12 = (c0 * c1).sum(-1)
            r0, r1 = (c0 * res).sum(-1), (c1 * res).sum(-1)
            det = (a11 * a22 - a12 * a12).clamp_min(1e-300)
            step = torch.stack(((a22 * r0 - a12 * r1) / det, (a11 * r1 - a12 * r0) / det), dim=-1)
            u_new = self._clamp_params(k, u + step)
            b_new = aligned(u_new)
            err_new = ((q - b_new) ** 2).sum(-1)
            ok = err_new <= err
            u = torch.where(ok[:, None], u_new, u)
            b0 = torch.where(ok[:, None], b_new, b0)
            err = torch.where(ok, err_new, err)
            lam = torch.where(ok, lam * 0.1, lam * 100.0).clamp(1e-9, 1e6)
        return b0, geodesic_angle(q, b0)

    def _nearest_on_faces(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest boundary point ``(n, 4)`` and its geodesic angle ``(n,)`` (rad) for ``q (n, 4)``."""
        if self._banks is None:
            self._banks = self._build_banks()
        found = []
        for bank, _ in self._banks:
            ang = torch.empty(len(q), dtype=q.dtype)
            idx = torch.empty(len(q), dtype=torch.int64)
            bank32, q32 = bank.to(torch.float32).T.contiguous(), q.to(torch.float32)
            for i in range(0, len(q), 4096):
                dots = q32[i : i + 4096] @ bank32
                hi, j_hi = dots.max(dim=1)
                lo, j_lo = dots.min(dim=1)
                m, j = torch.where(hi >= -lo, hi, -lo).double(), torch.where(hi >= -lo, j_hi, j_lo)
                ang[i : i + 4096], idx[i : i + 4096] = 2.0 * torch.acos(m.clamp(max=1.0)), j
            found.append((ang.numpy(), idx.numpy()))
        coarse = np.min([f[0] for f in found], axis=0)
        best_q = q.clone()
        best_a = torch.full(q.shape[:1], math.inf, dtype=q.dtype)
        slack = math.radians(self.bank_spacing_deg)
        for k, ((_, params), (ang, idx)) in enumerate(zip(self._banks, found, strict=True)):
            sel = torch.as_tensor(np.nonzero(ang <= coarse + slack)[0])
            if len(sel) == 0:
                continue
            pts, a = self._refine(k, q[sel], params[torch.as_tensor(idx[sel.numpy()])])
            better = a < best_a[sel]
            best_a[sel] = torch.where(better, a, best_a[sel])
            best_q[sel] = torch.where(better[:, None], pts, best_q[sel])
        return best_q, best_a

    def _flat_query(
        self, q: object, fn: Callable[[torch.Tensor], torch.Tensor], k: int
    ) -> torch.Tensor:
        t = as_unit_quaternion64(q)
        flat, restore = flatten_batch(t, 1)
        return restore(fn(flat), k)

    def boundary_distance_deg(self, q: object) -> torch.Tensor:
        """Signed geodesic distance (degrees) to the boundary of the valid set, ``(...)``; > 0 inside.

        Approximate: a bank of boundary samples searched by ``|q·b|`` (sign-invariant), then
        Levenberg–Marquardt on the boundary's parametrisation.
        """

        def fn(flat: torch.Tensor) -> torch.Tensor:
            _, a = self._nearest_on_faces(flat)
            inside = self.contains(flat)
            return torch.where(inside, 1.0, -1.0).to(flat.dtype) * torch.rad2deg(a)

        return self._flat_query(q, fn, 0)

    def nearest_valid_angle_rad(self, q: object) -> torch.Tensor:
        """Geodesic angle (rad) from each orientation to the nearest valid one, ``(...)``; 0 if valid."""

        def fn(flat: torch.Tensor) -> torch.Tensor:
            out = torch.zeros(flat.shape[:1], dtype=flat.dtype)
            bad = ~self.contains(flat)
            if bool(bad.any()):
                out[bad] = self._nearest_on_faces(flat[bad])[1]
            return out

        return self._flat_query(q, fn, 0)

    def project(self, q: object) -> torch.Tensor:
        """The nearest valid orientation ``(..., 4)`` (valid inputs come back unchanged)."""

        def fn(flat: torch.Tensor) -> torch.Tensor:
            out = flat.clone()
            bad = ~self.contains(flat)
            if bool(bad.any()):
                out[bad] = self._nearest_on_faces(flat[bad])[0]
            return out

        return self._flat_query(q, fn, 1)
