"""Projection onto a joint-limit model (:meth:`armtrack.limits.model.JointLimitModel.project`,
"the clamp") and the clamp samples a model file stores.

* :func:`project` returns a valid orientation near each query; valid ones come back unchanged.
* The **samples** method (:func:`project_samples`): the normalised mean of the ``k`` stored
  training samples nearest in geodesic angle, found by :func:`neighbour_mean`; where that mean
  misses the model, the gradient method at margin 0 from it.
* The **gradient** method (:func:`project_gradient`): damped Newton steps along the level's
  gradient to a target level (:func:`newton_to_level`) and, where that misses, bisection toward
  the centre of the strongest primitive (:func:`bisect_inside`), so the result is always inside.
* :func:`boundary_scale` turns angles into level units (median ``|∇g|`` per radian at the
  surface); :func:`round_to`, :func:`read_clamp_samples` and :func:`check_clamp_samples` write,
  read and check the stored samples.

Chart points are ``(n, 3)`` in the model's chart (:mod:`armtrack.limits.chart`; radians for
``rotvec``); quaternions are ``(n, 4)`` (w, x, y, z). How the clamp works and what it guarantees:
docs/limits_queries.md ("Projection").
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Literal

import torch

from armtrack.limits.chart import Chart
from armtrack.limits.field import BlobField, activations
from armtrack.limits.kernel import TensorCache

__all__ = [
    "ProjectMethod",
    "bisect_inside",
    "boundary_scale",
    "check_clamp_samples",
    "check_project_args",
    "neighbour_mean",
    "newton_to_level",
    "project",
    "project_gradient",
    "project_samples",
    "read_clamp_samples",
    "round_to",
]

ProjectMethod = Literal["samples", "gradient"]
_KNN_ROWS = 4096  # query rows per block of the device k-nearest-neighbour search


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
    a = activations(xs, c, e, k)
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


def check_project_args(
    method: ProjectMethod | None, k: int, margin_deg: float | None, has_samples: bool
) -> ProjectMethod:
    """The method :func:`project` uses: ``method``, or the default where it is None.

    Raises:
        ValueError: an unknown ``method``, ``k < 1``, ``margin_deg`` with ``"samples"``, or
            ``"samples"`` without clamp samples.
    """
    if method is None:
        method = "samples" if has_samples and margin_deg is None else "gradient"
    if method not in ("samples", "gradient"):
        raise ValueError(f"method: expected 'samples', 'gradient' or None, got {method!r}")
    if method == "samples":
        if not has_samples:
            raise ValueError(
                "method='samples': this model stores no clamp samples (a model file written "
                "before they existed); refit it with `armtrack limits fit` or use "
                "method='gradient'"
            )
        if margin_deg is not None:
            raise ValueError(
                "margin_deg: only the 'gradient' method has a margin; pass method='gradient' "
                "or leave margin_deg out"
            )
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"k: expected an integer >= 1, got {k!r}")
    return method


def project(
    q: torch.Tensor,
    x: torch.Tensor,
    tensors: TensorCache,
    *,
    method: ProjectMethod,
    k: int,
    margin_deg: float,
    fallback_margin_deg: float,
    scale: float,
    iterations: int,
) -> torch.Tensor:
    """Valid orientations ``(..., 4)`` near unit quaternions ``q (..., 4)`` (w, x, y, z).

    Args:
        q: checked unit quaternions ``(..., 4)``, detached.
        x: their chart points ``(..., 3)``.
        tensors: the model's tensors (field, chart, clamp samples).
        method: from :func:`check_project_args`.
        k: neighbours averaged by ``"samples"``.
        margin_deg: the ``"gradient"`` method's target, degrees inside the boundary.
        fallback_margin_deg: the margin of the last fallback of ``"samples"`` (degrees).
        scale: the model's boundary scale (level units per radian).
        iterations: Newton steps of the gradient method.

    Returns:
        ``(..., 4)``: inside points unchanged (bit for bit), the others inside the model, each on
        its input's hemisphere (``dot(out, q) >= 0``).
    """
    flat_q, flat_x = q.reshape(-1, 4), x.reshape(-1, 3)
    blobs = tensors(flat_x).field
    g = blobs.level(flat_x)
    out = flat_q.clone()
    bad = torch.nonzero(g < 0).flatten()
    if bad.numel():
        if method == "samples":
            qb = project_samples(
                flat_q[bad], flat_x[bad], tensors, k, iterations, scale, fallback_margin_deg
            )
        else:
            qb = project_gradient(flat_x[bad], tensors, margin_deg, iterations, scale)
        sign = torch.where((qb * flat_q[bad]).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(qb)
        out[bad] = qb * sign
    return out.reshape(q.shape)


def project_gradient(
    x: torch.Tensor, tensors: TensorCache, margin_deg: float, iterations: int, scale: float
) -> torch.Tensor:
    """Chart points ``(n, 3)`` outside → quaternions ``(n, 4)`` (canonical sign) at least
    ``margin_deg`` inside (``scale``: level units per radian)."""
    on = tensors(x)
    target = torch.full_like(x[:, 0], math.radians(margin_deg) * scale)
    xb = newton_to_level(on.field, x, target, iterations, tensors.chart.radius)
    xb = bisect_inside(on.field, x, xb, target)
    return on.chart.from_chart(xb)


def project_samples(
    q: torch.Tensor,
    x: torch.Tensor,
    tensors: TensorCache,
    k: int,
    iterations: int,
    scale: float,
    fallback_margin_deg: float,
) -> torch.Tensor:
    """Quaternions ``q (n, 4)`` outside (chart points ``x (n, 3)``) → quaternions ``(n, 4)``
    inside: the mean of the ``k`` geodesically nearest clamp samples, else the gradient
    projection (margin 0) from that mean, else (rounding at the boundary) the gradient
    projection from ``q`` at ``fallback_margin_deg``."""
    qy = neighbour_mean(q, k, tensors)
    on = tensors(x)
    chart, blobs = on.chart, on.field
    # judged on the quaternion returned (chart round trip included), as contains() will
    xy = chart.to_chart(qy)
    miss = torch.nonzero(blobs.level(xy) < 0).flatten()
    if miss.numel():
        qy[miss] = project_gradient(xy[miss], tensors, 0.0, iterations, scale)
        still = miss[blobs.level(chart.to_chart(qy[miss])) < 0]
        if still.numel():
            qy[still] = project_gradient(x[still], tensors, fallback_margin_deg, iterations, scale)
    return qy


def neighbour_mean(q: torch.Tensor, k: int, tensors: TensorCache) -> torch.Tensor:
    """Unit quaternions ``(n, 4)``: the normalised mean of the ``k`` clamp samples nearest to
    each of ``q (n, 4)`` in geodesic angle, each sample on ``q``'s hemisphere.

    For unit quaternions ``|q − s|² = 2 − 2 q·s``, so the nearest of ``±s`` in R⁴ is the one at
    the smallest angle: on the CPU a ``scipy`` k-d tree over ``±`` the samples (built at the
    first call and kept in ``tensors``), on other devices ``|q·s|`` and ``topk``.
    """
    samples = tensors.clamp_quaternions
    k = min(k, samples.shape[0])
    if q.device.type == "cpu":
        if tensors.clamp_tree is None:
            from scipy.spatial import cKDTree

            # sliding-midpoint splits and leaves of 32 suit samples on a thin shell of S³
            tensors.clamp_tree = cKDTree(
                torch.cat([samples, -samples]).numpy(),
                leafsize=32,
                balanced_tree=False,
                compact_nodes=False,
            )
        tree = tensors.clamp_tree
        _, idx = tree.query(q.to(torch.float64).numpy(), k=k, workers=torch.get_num_threads())
        idx = torch.as_tensor(idx, dtype=torch.long).reshape(q.shape[0], k)
        mean = torch.from_numpy(tree.data)[idx].sum(1)  # the tree's ±samples
    else:
        s = tensors(q).clamp_quaternions
        sums = []
        for qb in q.split(_KNN_ROWS):
            dots = qb @ s.T
            idx = dots.abs().topk(k, dim=-1).indices
            nb = s[idx] * torch.sign(torch.gather(dots, 1, idx)).unsqueeze(-1)
            sums.append(nb.sum(1))
        mean = torch.cat(sums)
    mean = mean / torch.linalg.vector_norm(mean, dim=-1, keepdim=True)
    return mean.to(q.dtype)
