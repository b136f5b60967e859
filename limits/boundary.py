"""Boundary points of a quaternion field by overlapping angular sectors ("stereoradians").

Around the cloud's centre of mass, the sphere of directions is covered by ``n_sectors`` cones
(axes on a Fibonacci lattice, half-angle wide enough that neighbouring cones overlap). In each cone
the sample farthest from the centre of mass is a point of the field's outer boundary (Herda et al.,
§4.1). Points are chart points ``(n, 3)``; see :mod:`armtrack.limits.chart`.
"""

from __future__ import annotations

import math

import torch

__all__ = ["fibonacci_sphere", "stereoradian_boundary"]


def fibonacci_sphere(n: int, *, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """``n`` nearly uniform unit vectors ``(n, 3)`` (a Fibonacci lattice); deterministic.

    Example:
        >>> d = fibonacci_sphere(100)
        >>> bool(torch.allclose(d.norm(dim=-1), torch.ones(100, dtype=torch.float64)))
        True
    """
    if n < 1:
        raise ValueError(f"n: expected at least 1 direction, got {n}")
    i = torch.arange(n, dtype=dtype) + 0.5
    z = 1 - 2 * i / n
    r = torch.sqrt((1 - z * z).clamp_min(0))
    phi = i * math.pi * (3 - math.sqrt(5))
    return torch.stack((r * torch.cos(phi), r * torch.sin(phi), z), dim=-1)


def stereoradian_boundary(
    points: torch.Tensor,
    centre: torch.Tensor | None = None,
    *,
    n_sectors: int = 400,
    overlap: float = 1.5,
    min_points: int = 3,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The farthest sample of each angular sector around the centre of mass.

    Args:
        points: chart points ``(n, 3)``.
        centre: ``(3,)``; defaults to the points' mean (the centre of mass).
        n_sectors: number of cones covering the sphere of directions.
        overlap: cone half-angle as a multiple of the lattice's mean angular spacing (> 1 makes
            neighbouring sectors overlap, as in the paper).
        min_points: sectors holding fewer samples are skipped (no boundary evidence there).

    Returns:
        ``(boundary, sector_index)``: unique boundary points ``(m, 3)`` and, for each, the first
        sector that chose it ``(m,)``.
    """
    if points.ndim != 2 or points.shape[-1] != 3 or points.shape[0] < 4:
        raise ValueError(f"points: expected shape (n >= 4, 3), got {tuple(points.shape)}")
    c = points.mean(0) if centre is None else centre.to(points)
    v = points - c
    r = torch.linalg.vector_norm(v, dim=-1)
    u = v / r.clamp_min(1e-12).unsqueeze(-1)
    dirs = fibonacci_sphere(n_sectors, dtype=points.dtype).to(points.device)
    spacing = math.sqrt(4 * math.pi / n_sectors)
    cos_half = math.cos(min(overlap * spacing, math.pi / 2))
    best = torch.full((n_sectors,), -1, dtype=torch.long)
    chunk = 8192
    best_r = torch.full((n_sectors,), -1.0, dtype=points.dtype)
    counts = torch.zeros(n_sectors, dtype=torch.long)
    for s in range(0, points.shape[0], chunk):
        cos = u[s : s + chunk] @ dirs.T  # (chunk, sectors)
        inside = cos >= cos_half
        counts += inside.sum(0)
        rr = torch.where(inside, r[s : s + chunk, None], torch.full_like(cos, -1.0))
        val, idx = rr.max(0)
        better = val > best_r
        best_r = torch.where(better, val, best_r)
        best = torch.where(better, idx + s, best)
    ok = (counts >= min_points) & (best >= 0)
    chosen, first = torch.unique(best[ok], return_inverse=True)
    sector_of = torch.full((chosen.shape[0],), -1, dtype=torch.long)
    sectors = torch.nonzero(ok).flatten()
    sector_of.scatter_reduce_(0, first, sectors, reduce="amin", include_self=False)
    return points[chosen], sector_of
