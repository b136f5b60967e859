"""The 3-D chart in which the quaternion field is fitted.

A cloud of shoulder orientations is centred on its mean rotation ``q_c`` (chordal L2 mean), so
that each sample becomes a relative rotation ``r = q_c⁻¹ ⊗ q`` with ``w >= 0``. Two charts map
``r`` to a point ``x ∈ R³``:

* ``"vector"`` — the quaternion's vector part ``(x, y, z)`` of ``r``: ``|x| = sin(θ/2)``, the
  paper's choice, a ball of radius 1;
* ``"rotvec"`` — the rotation vector (log map) ``axis · θ`` of ``r``: ``|x| = θ`` radians, a ball
  of radius π, angles to scale everywhere.

Centring first makes the chart valid for the whole cloud: no sample sits near ``w = 0`` (a
relative rotation of 180°), where ``q`` and ``−q`` would land on opposite sides of the chart.
Because ``r`` is taken with ``w >= 0``, ``q`` and ``−q`` map to the same point: every field
defined on the chart is even in ``q`` (the double cover). Why the rotation vector is the
default: docs/limits_queries.md ("The chart").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch

from armtrack.limits.rotations import (
    axis_angle_to_quaternion,
    canonical_quaternion,
    quaternion_multiply,
)

__all__ = ["CHARTS", "Chart"]

CHARTS = ("rotvec", "vector")
ChartKind = Literal["rotvec", "vector"]


@dataclass(frozen=True)
class Chart:
    """A chart centred on ``centre`` (unit quaternion (w, x, y, z), float64, shape ``(4,)``)."""

    kind: ChartKind
    centre: torch.Tensor
    _left_t: dict[tuple[torch.dtype, torch.device], torch.Tensor] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )
    """``Lᵀ`` of :meth:`_left_matrix` per dtype and device, made at first use."""

    def __post_init__(self) -> None:
        if self.kind not in CHARTS:
            raise ValueError(f"chart kind: expected one of {CHARTS}, got {self.kind!r}")

    @property
    def radius(self) -> float:
        """Radius of the chart's ball (1 for ``vector``, π for ``rotvec``)."""
        return 1.0 if self.kind == "vector" else float(torch.pi)

    def _left_matrix(self, like: torch.Tensor) -> torch.Tensor:
        """``L (4, 4)`` with ``q_c⁻¹ ⊗ q = q @ Lᵀ`` (the Hamilton product as one matmul)."""
        w, x, y, z = self.centre.to(like).unbind(-1)
        # Left multiplication by the conjugate (w, −x, −y, −z).
        return torch.stack(
            (
                torch.stack((w, x, y, z)),
                torch.stack((-x, w, z, -y)),
                torch.stack((-y, -z, w, x)),
                torch.stack((-z, y, -x, w)),
            )
        )

    def left_t(self, like: torch.Tensor) -> torch.Tensor:
        """``Lᵀ (4, 4)`` in ``like``'s dtype and device (cached): ``q_c⁻¹ ⊗ q = q @ Lᵀ``."""
        key = (like.dtype, like.device)
        lt = self._left_t.get(key)
        if lt is None:
            lt = self._left_t[key] = self._left_matrix(like).T
        return lt

    def relative(self, q: torch.Tensor) -> torch.Tensor:
        """``q_c⁻¹ ⊗ q`` with ``w >= 0``: ``(..., 4)`` → ``(..., 4)``."""
        return canonical_quaternion(q @ self.left_t(q))

    def to_chart(self, q: torch.Tensor) -> torch.Tensor:
        """Unit quaternions ``(..., 4)`` → chart points ``(..., 3)`` (same for ``q`` and ``−q``).

        A fused path (one 4×4 matmul, then the log map), differentiable everywhere (the
        rotation vector uses a series expansion at the centre).
        """
        r = q @ self.left_t(q)
        w = r[..., :1]
        v = r[..., 1:]
        if self.kind == "vector":
            return torch.where(w < 0, -v, v)
        # the sign of w and the log map's radial factor in one (..., 1) scale: fewer passes over
        # (..., 3) than flipping v first
        aw = w.abs()
        n = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
        small = n < 1e-6
        ns = torch.where(small, torch.ones_like(n), n)
        n2 = n * n
        scale = torch.where(
            small,
            2.0 / aw.clamp_min(1e-12) * (1.0 - n2 / (3.0 * (aw * aw).clamp_min(1e-12))),
            2.0 * torch.atan2(ns, aw) / ns,
        )
        return v * torch.where(w < 0, -scale, scale)

    def from_chart(self, x: torch.Tensor) -> torch.Tensor:
        """Chart points ``(..., 3)`` → unit quaternions ``(..., 4)``, canonical sign.

        Vector-chart points outside the unit ball are pulled back onto it (``w = 0``).
        """
        if self.kind == "vector":
            n2 = (x * x).sum(-1, keepdim=True)
            scale = torch.where(n2 > 1, torch.rsqrt(n2.clamp_min(1e-30)), torch.ones_like(n2))
            v = x * scale
            w = torch.sqrt((1 - (v * v).sum(-1, keepdim=True)).clamp_min(0))
            r = torch.cat((w, v), dim=-1)
        else:
            r = axis_angle_to_quaternion(x)
        return canonical_quaternion(quaternion_multiply(self.centre.to(x), r))

    def angle_scale(self, x: torch.Tensor) -> torch.Tensor:
        """Radians of rotation per chart unit at ``x`` along the radial direction, ``(...,)``.

        For ``rotvec`` this is 1; for ``vector`` it is ``2 / cos(θ/2)`` with ``sin(θ/2) = |x|``.
        """
        if self.kind == "rotvec":
            return torch.ones_like(x[..., 0])
        c = torch.sqrt((1 - (x * x).sum(-1)).clamp_min(1e-6))
        return 2.0 / c

    def to_dict(self) -> dict[str, object]:
        return {"kind": self.kind, "centre_wxyz": [float(v) for v in self.centre]}
