"""The fused quaternion → level kernel, and a model's tensors per dtype and device.

:func:`fused_level` evaluates the level ``g = log f − log iso`` ``(n,)`` of unit quaternions
``(n, 4)`` (w, x, y, z) — chart map and field in one pass of about 20 small ops, values only —
and, when asked, the certified inside radius ``(n,)`` in radians: every orientation within that
geodesic angle is inside the model. It is what an optimiser's inner loop calls, a handful of
poses at a time, where the number of small ops decides the cost. It gives the values of the
general path (:meth:`armtrack.limits.chart.Chart.to_chart` then
:meth:`armtrack.limits.field.BlobField.level`) to rounding. The derivation is in
docs/limits_queries.md ("The fused kernel", "The inside radius").

:class:`TensorCache` holds what a model needs in each dtype and device it is queried in (field,
chart, kernel tables, lookup grid, clamp samples), each built at first use and then kept.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import torch

from armtrack.limits.chart import Chart
from armtrack.limits.field import EXP_FLOOR, FAST_CHUNK, BlobField
from armtrack.limits.lookup import LookupGrid

__all__ = ["DeviceTensors", "QuaternionTables", "TensorCache", "fused_level", "quaternion_tables"]


class QuaternionTables(NamedTuple):
    """The constants of :func:`fused_level` in one dtype and device (``P`` primitives)."""

    m_all: torch.Tensor
    """``[L | c L₁₋₃ W₀₋₂]`` ``(4, 4 + P)``: ``L`` the chart centre's left product, ``W`` the
    field's activation table, ``c = 2`` for ``rotvec``, 1 for ``vector``."""
    w3: torch.Tensor
    """``c² W₃`` ``(1, P)``: the factors of ``|x|²``."""
    w4: torch.Tensor
    """``W₄ − log iso`` ``(P,)``: the constant terms."""
    radii: torch.Tensor
    """The primitives' radii ``e_i`` ``(P,)`` (chart units)."""
    c1: float
    """``1 − log(iso) / k``."""
    rotvec: bool
    """Whether the chart is the rotation vector (else the quaternion's vector part)."""
    stickiness: float
    """``k`` of the field."""


def quaternion_tables(chart: Chart, blobs: BlobField, like: torch.Tensor) -> QuaternionTables:
    """The tables of :func:`fused_level` for ``chart`` and ``blobs`` (both already in ``like``'s
    dtype and device)."""
    lt = chart.left_t(like)
    w, _ = blobs.tables_like(lt)
    c = 2.0 if chart.kind == "rotvec" else 1.0
    m_all = torch.cat((lt, c * (lt[:, 1:] @ w[:3])), -1).contiguous()
    log_iso = math.log(blobs.iso)
    return QuaternionTables(
        m_all,
        (c * c) * w[3:4].contiguous(),
        w[4] - log_iso,
        blobs.radii,
        1.0 - log_iso / blobs.stickiness,
        chart.kind == "rotvec",
        blobs.stickiness,
    )


def fused_level(
    flat: torch.Tensor, tab: QuaternionTables, radius: bool
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Level ``(n,)`` and, with ``radius``, the certified inside radius ``(n,)`` (radians) of unit
    quaternions ``flat (n, 4)`` (w, x, y, z), values only, in blocks of ``FAST_CHUNK`` rows.

    ``q`` and ``−q`` give the same values. No checks and no autograd: ``flat`` must be unit
    quaternions in ``tab``'s dtype and device.
    """
    if 0 < flat.shape[0] <= FAST_CHUNK:  # the optimisers' case: no concatenation
        return _fused_rows(flat, tab, radius)
    parts = [
        _fused_rows(flat[s : s + FAST_CHUNK], tab, radius)
        for s in range(0, flat.shape[0], FAST_CHUNK)
    ]
    if not parts:
        return flat.new_zeros(0), flat.new_zeros(0) if radius else None
    g = torch.cat([p[0] for p in parts])
    return g, torch.cat([p[1] for p in parts]) if radius else None  # type: ignore[misc]


def _fused_rows(
    flat: torch.Tensor, tab: QuaternionTables, radius: bool
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """One block of :func:`fused_level` (see docs/limits_queries.md for the derivation)."""
    m_all, w3, w4, e, c1, rotvec, k = tab
    w, v, vw = (flat @ m_all).split((1, 3, w3.shape[-1]), -1)
    n = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    if rotvec:  # the tables hold the factors 2 (of x·W) and 4 (of |x|²)
        t = torch.atan(n / w)
        s = t / n.clamp_min(torch.finfo(n.dtype).tiny)
    else:
        t, s = n, torch.copysign(torch.ones_like(w), w)
    a = torch.addmm(w4, t * t, w3).addcmul_(s, vw)  # (n, P)
    rad = None
    if radius:
        # ê_i − |x − c_i| = e_i (√c1 − √(c1 − a_i / k)),  c1 = 1 − log(iso) / k
        rho = (e * (math.sqrt(c1) - (a * (-1.0 / k)).add_(c1).clamp_min_(0.0).sqrt_())).amax(
            -1, keepdim=True
        )
        if rotvec:
            ax = 2.0 * t.abs()  # |x|, the angle of r
            rho = torch.minimum(rho, 0.99 * (math.pi - ax))
            rad = rho * torch.sinc((ax + rho) / (2.0 * math.pi))  # ρ · sin(θ'/2) / (θ'/2)
        else:
            rad = 2.0 * torch.minimum(rho, w.abs())
        rad = rad.clamp_min(0.0)[:, 0]
    m = a.amax(-1, keepdim=True)
    lse = m + torch.log(a.sub_(m).clamp_min_(EXP_FLOOR).exp_().sum(-1, keepdim=True))
    return lse[:, 0], rad


class DeviceTensors:
    """A model's tensors in one dtype on one device; the lazy ones are made at first use."""

    def __init__(self, owner: TensorCache, like: torch.Tensor) -> None:
        self._owner = owner
        self._like = like.new_empty(0)
        self.field = owner.field.to(like.dtype, like.device)
        """The field (:class:`armtrack.limits.field.BlobField`) in this dtype and device."""
        self.chart = Chart(
            owner.chart.kind, owner.chart.centre.to(dtype=like.dtype, device=like.device)
        )
        """The chart in this dtype and device."""
        self.lookup: LookupGrid | None = None
        """The lookup grid of ``contains``, once a batch large enough has built it."""
        self._tables: QuaternionTables | None = None
        self._clamp: torch.Tensor | None = None

    @property
    def tables(self) -> QuaternionTables:
        """The tables of :func:`fused_level`."""
        if self._tables is None:
            self._tables = quaternion_tables(self.chart, self.field, self._like)
        return self._tables

    @property
    def clamp_quaternions(self) -> torch.Tensor:
        """The clamp samples as unit quaternions ``(m, 4)`` in this dtype and device."""
        if self._clamp is None:
            base = self._owner.clamp_quaternions
            self._clamp = base.to(dtype=self._like.dtype, device=self._like.device)
        return self._clamp


class TensorCache:
    """A model's tensors per ``(dtype, device)``: ``cache(like)`` → :class:`DeviceTensors`.

    Args:
        field: the model's field, float64.
        chart: the model's chart, float64 centre.
        clamp_samples: chart points ``(m, 3)`` float64 of the clamp samples, or None.
    """

    def __init__(
        self, field: BlobField, chart: Chart, clamp_samples: torch.Tensor | None = None
    ) -> None:
        self.field = field
        self.chart = chart
        self.clamp_samples = clamp_samples
        self.clamp_tree: Any = None
        """The clamp's nearest-neighbour index over the samples (CPU), made at first use by
        :mod:`armtrack.limits.clamp`."""
        self._clamp_quaternions: torch.Tensor | None = None
        self._entries: dict[tuple[torch.dtype, torch.device], DeviceTensors] = {}

    def __call__(self, like: torch.Tensor) -> DeviceTensors:
        key = (like.dtype, like.device)
        entry = self._entries.get(key)
        if entry is None:
            entry = self._entries[key] = DeviceTensors(self, like)
        return entry

    def built(self) -> list[tuple[torch.dtype, torch.device]]:
        """The ``(dtype, device)`` pairs queried so far."""
        return list(self._entries)

    @property
    def clamp_quaternions(self) -> torch.Tensor:
        """The clamp samples as unit quaternions ``(m, 4)`` float64 (the chart's sign).

        Raises:
            ValueError: the model has no clamp samples.
        """
        if self._clamp_quaternions is None:
            if self.clamp_samples is None:
                raise ValueError("this model stores no clamp samples")
            self._clamp_quaternions = self.chart.from_chart(self.clamp_samples)
        return self._clamp_quaternions
