"""Projection helpers of :meth:`armtrack.limits.model.JointLimitModel.project` (the clamp), and the
stored clamp samples.

* The **gradient** clamp moves chart points along the level's gradient to a target level
  (:func:`newton_to_level`, damped Newton) and, where that misses, bisects toward the centre of
  the strongest primitive (:func:`bisect_inside`), so the result is always inside the model.
  :func:`boundary_scale` turns angles into level units (median ``|∇g|`` per radian at the
  surface).
* The **samples** clamp uses training samples within a shell inside the boundary, stored in the
  model file as ``"clamp_samples"`` (chart coordinates rounded by :func:`round_to`, read back and
  checked by :func:`read_clamp_samples` / :func:`check_clamp_samples`); the nearest-neighbour
  search lives on the model (it caches its k-d tree).

Chart points are ``(n, 3)`` in the model's chart (:mod:`armtrack.limits.chart`; radians for ``rotvec``).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from armtrack.limits.chart import Chart
from armtrack.limits.field import BlobField, _activations

__all__ = [
    "bisect_inside",
    "boundary_scale",
    "check_clamp_samples",
    "newton_to_level",
    "read_clamp_samples",
    "round_to",
]


def round_to(x: torch.Tensor, decimals: int) -> torch.Tensor:
    """``x`` rounded to ``10**-decimals`` (the values a model file stores, so that a loaded
    model answers exactly like the fitted one)."""
    scale = 10.0**decimals
    return torch.round(x * scale) / scale


def check_clamp_samples(s: torch.Tensor) -> torch.Tensor:
    if s.ndim != 2 or s.shape[1] != 3 or s.shape[0] < 1:
        raise ValueError(
            f"clamp_samples: expected chart points of shape (n, 3) with n >= 1, got shape "
            f"{tuple(s.shape)}; refit the model or delete the key 'clamp_samples' (project then "
            f"uses method='gradient')"
        )
    if not bool(torch.isfinite(s).all()):
        raise ValueError(
            "clamp_samples: expected finite chart points, found NaN or infinity; refit the model "
            "or delete the key 'clamp_samples' (project then uses method='gradient')"
        )
    return s.contiguous()


def read_clamp_samples(entry: object) -> torch.Tensor | None:
    """The ``"clamp_samples"`` entry of a model file → ``(n, 3)`` float64, or None if absent."""
    if entry is None:
        return None
    if not isinstance(entry, Mapping) or "points" not in entry:
        raise ValueError(
            "clamp_samples: expected an object with 'points' (a list of [x, y, z]); refit the "
            "model or delete the key 'clamp_samples' (project then uses method='gradient')"
        )
    try:
        pts = torch.tensor(entry["points"], dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(
            "clamp_samples: 'points' must be a list of [x, y, z] numbers; refit the model or "
            "delete the key 'clamp_samples' (project then uses method='gradient')"
        ) from None
    return check_clamp_samples(pts)


def newton_to_level(
    blobs: BlobField, x: torch.Tensor, target: torch.Tensor, iterations: int, chart_radius: float
) -> torch.Tensor:
    """Move chart points ``x (n, 3)`` along ``∇g`` until ``g(x) = target`` (damped Newton).

    Points stop as soon as their level lies in ``[target, target + 1e-4]`` (at or just above
    the target, far below the model's accuracy: a result aimed at the boundary is then inside
    it, not 1e-5 outside); only the others are evaluated again.
    """
    max_step = 0.25 * chart_radius
    y = x.reshape(-1, 3).clone()
    tgt = target.reshape(-1) + 0.5e-4  # the middle of the window
    active = torch.arange(y.shape[0], device=y.device)
    for _ in range(iterations):
        if active.numel() == 0:
            break
        ya = y[active]
        g, grad = blobs.level_and_grad(ya)
        err = tgt[active] - g
        moving = err.abs() > 0.5e-4
        gn2 = (grad * grad).sum(-1).clamp_min(1e-12)
        step = (err / gn2).unsqueeze(-1) * grad
        sn = torch.linalg.vector_norm(step, dim=-1, keepdim=True)
        step = step * torch.clamp(max_step / sn.clamp_min(1e-30), max=1.0)
        y[active] = torch.where(moving.unsqueeze(-1), ya + step, ya)
        active = active[moving]
    return y.reshape(x.shape)


def bisect_inside(
    blobs: BlobField, x: torch.Tensor, xb: torch.Tensor, target: torch.Tensor
) -> torch.Tensor:
    """Where Newton's result ``xb`` is not inside, bisect from ``x`` towards a primitive centre."""
    g = blobs.level(xb)
    miss = g < 0
    if not bool(miss.any()):
        return xb
    xs = x[miss]
    # The centre of the primitive with the largest activation at x (its own level is >= k > 0).
    c, e, k = blobs.centres.to(xs), blobs.radii.to(xs), blobs.stickiness
    a = _activations(xs, c, e, k)
    centre = c[a.argmax(-1)]
    lo = torch.zeros(xs.shape[0], 1, dtype=xs.dtype, device=xs.device)  # outside end
    hi = torch.ones_like(lo)  # inside end (the centre)
    t_target = target[miss]
    for _ in range(30):  # 30 halvings: to ~1e-9 of a segment at most a chart's width (~2π) long
        mid = 0.5 * (lo + hi)
        gm = blobs.level(xs + mid * (centre - xs))
        ok = (gm >= t_target).unsqueeze(-1)
        hi = torch.where(ok, mid, hi)
        lo = torch.where(ok, lo, mid)
    out = xb.clone()
    out[miss] = xs + hi * (centre - xs)
    return out


def boundary_scale(blobs: BlobField, chart: Chart, x: torch.Tensor) -> float:
    """Median ``|∇g|`` per radian of rotation at boundary points of the fitted surface."""
    g = blobs.level(x)
    # Samples nearest the surface, moved onto it.
    near = x[torch.argsort(g.abs())[: min(2000, x.shape[0])]]
    xb = newton_to_level(
        blobs, near, torch.zeros(near.shape[0], dtype=near.dtype), 12, chart.radius
    )
    _, grad = blobs.level_and_grad(xb)
    per_rad = torch.linalg.vector_norm(grad, dim=-1) / chart.angle_scale(xb)
    return float(per_rad.median())
