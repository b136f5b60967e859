"""A conservative lookup grid that answers ``contains`` without evaluating every primitive.

A box around the valid set is cut into cells labelled *inside*, *outside* or *uncertain* from
rigorous bounds on the level over each cell (uncertain cells split again into subcells). Queries
in certain cells are answered by one table look-up; only those in uncertain subcells, a thin
shell around the boundary, evaluate the field exactly: the answer is identical to
``level(x) >= 0``. The bounds: docs/limits_queries.md ("contains and the lookup grid").
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

from armtrack.limits.field import BlobField

__all__ = ["LookupGrid"]

INSIDE, OUTSIDE, UNCERTAIN = 1, 0, 2


@dataclass(frozen=True)
class LookupGrid:
    """Cells ``labels (n0, n1, n2)`` int8 over a box ``lo (3,)`` + cell size ``h`` (chart units)."""

    blobs: BlobField
    lo: torch.Tensor
    h: float
    labels: torch.Tensor
    sub_index: torch.Tensor
    """``(n0 * n1 * n2,)`` int64: for each uncertain cell its block in ``sub_labels``, else −1."""
    sub_labels: torch.Tensor
    """``(blocks, s, s, s)`` int8: labels of the subcells of each uncertain cell."""
    sub: int
    padded: torch.Tensor = dataclasses.field(init=False, repr=False)
    """``((n0 + 2) (n1 + 2) (n2 + 2),)`` int8: ``labels`` framed by one layer of *outside* cells,
    so that a query's clamped cell index needs no separate in-box test."""
    padded_sub_index: torch.Tensor = dataclasses.field(init=False, repr=False)
    """``sub_index`` on the padded cells (−1 on the frame)."""
    strides: torch.Tensor = dataclasses.field(init=False, repr=False)
    """``(3,)`` int64 strides of the padded grid."""

    def __post_init__(self) -> None:
        n0, n1, n2 = self.labels.shape
        dev = self.labels.device
        padded = torch.full((n0 + 2, n1 + 2, n2 + 2), OUTSIDE, dtype=torch.int8, device=dev)
        padded[1:-1, 1:-1, 1:-1] = self.labels
        psub = torch.full((n0 + 2, n1 + 2, n2 + 2), -1, dtype=torch.long, device=dev)
        psub[1:-1, 1:-1, 1:-1] = self.sub_index.reshape(n0, n1, n2)
        strides = torch.tensor([(n1 + 2) * (n2 + 2), n2 + 2, 1], dtype=torch.long, device=dev)
        object.__setattr__(self, "padded", padded.reshape(-1))
        object.__setattr__(self, "padded_sub_index", psub.reshape(-1))
        object.__setattr__(self, "strides", strides)

    @staticmethod
    def _label(blobs: BlobField, centres: torch.Tensor, r: float) -> torch.Tensor:
        c, e, k = blobs.centres, blobs.radii, blobs.stickiness
        inv = k / (e * e)
        log_iso = math.log(blobs.iso)
        out = torch.empty(centres.shape[0], dtype=torch.int8, device=c.device)
        for s in range(0, centres.shape[0], 1 << 15):
            xs = centres[s : s + (1 << 15)]
            dist = torch.cdist(xs, c)
            g_lo = torch.logsumexp(k - inv * (dist + r) ** 2, dim=-1) - log_iso
            g_hi = torch.logsumexp(k - inv * (dist - r).clamp_min(0) ** 2, dim=-1) - log_iso
            lab = torch.full(g_lo.shape, UNCERTAIN, dtype=torch.int8, device=c.device)
            lab[g_lo >= 0] = INSIDE
            lab[g_hi < 0] = OUTSIDE
            out[s : s + xs.shape[0]] = lab
        return out

    @classmethod
    def build(
        cls, blobs: BlobField, chart_radius: float, cells: int = 64, sub: int = 3
    ) -> LookupGrid:
        """Label a grid of ``cells`` along the longest side; split uncertain cells ``sub``³ ways."""
        c, e, k = blobs.centres, blobs.radii, blobs.stickiness
        p = c.shape[0]
        reach = e * math.sqrt(1.0 + math.log(max(p, 1)) / k) * 1.01 + 1e-9
        lo = (c - reach[:, None]).min(0).values
        hi = (c + reach[:, None]).max(0).values
        lo = torch.maximum(lo, torch.full_like(lo, -chart_radius * 1.01))
        hi = torch.minimum(hi, torch.full_like(hi, chart_radius * 1.01))
        h = float((hi - lo).max()) / cells
        dims = torch.clamp(torch.ceil((hi - lo) / h).long(), min=1).tolist()
        grid = torch.stack(
            torch.meshgrid(*[torch.arange(d, device=c.device) for d in dims], indexing="ij"), -1
        ).reshape(-1, 3)
        centres = lo + (grid.to(c.dtype) + 0.5) * h
        labels = cls._label(blobs, centres, h * math.sqrt(3) / 2)
        unc = torch.nonzero(labels == UNCERTAIN).flatten()
        sub_index = torch.full((labels.numel(),), -1, dtype=torch.long, device=c.device)
        sub_index[unc] = torch.arange(unc.numel(), device=c.device)
        hs = h / sub
        off = torch.stack(
            torch.meshgrid(*[torch.arange(sub, device=c.device)] * 3, indexing="ij"), -1
        ).reshape(-1, 3)
        sub_centres = (lo + grid[unc].to(c.dtype) * h)[:, None, :] + (off.to(c.dtype) + 0.5) * hs
        sub_labels = cls._label(blobs, sub_centres.reshape(-1, 3), hs * math.sqrt(3) / 2)
        return cls(
            blobs,
            lo,
            h,
            labels.reshape(dims),
            sub_index,
            sub_labels.reshape(-1, sub, sub, sub),
            sub,
        )

    @property
    def uncertain_fraction(self) -> float:
        """Fraction of the box's volume where queries evaluate the field exactly."""
        return float((self.sub_labels == UNCERTAIN).sum()) / (self.labels.numel() * self.sub**3)

    def contains(self, x: torch.Tensor) -> torch.Tensor:
        """``level(x) >= 0`` for chart points ``x (..., 3)`` → bool ``(...)``.

        Each query's padded cell coordinates ``(x − lo) / h + 1`` are clamped to the frame of
        outside cells and truncated (= floored, being >= 0): three passes over the batch, then
        one integer product with the strides and one table look-up.
        """
        flat = x.reshape(-1, 3)
        n0, n1, n2 = self.labels.shape
        inv = 1.0 / self.h
        lo = self.lo.to(flat)
        # f = (x − lo) / h + 1, in one pass
        f = torch.addcmul(1.0 - lo * inv, flat, flat.new_tensor(inv))
        f.clamp_(min=flat.new_zeros(3), max=flat.new_tensor([n0 + 1.0, n1 + 1.0, n2 + 1.0]))
        i = f.to(torch.long)
        cell = i @ self.strides
        lab = self.padded[cell]
        out = lab == INSIDE
        unc = torch.nonzero(lab == UNCERTAIN).flatten()
        if unc.numel():
            s = self.sub
            fs = ((f[unc] - i[unc].to(f.dtype)) * s).long().clamp_(0, s - 1)
            block = self.padded_sub_index[cell[unc]]
            sl = self.sub_labels.reshape(-1)[((block * s + fs[:, 0]) * s + fs[:, 1]) * s + fs[:, 2]]
            out[unc] = sl == INSIDE
            exact = unc[sl == UNCERTAIN]
            if exact.numel():
                out[exact] = self.blobs.level(flat[exact]) >= 0
        return out.reshape(x.shape[:-1])
