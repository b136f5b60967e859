"""Fitting the blobby implicit surface to a quaternion field (Herda et al. §4, and beyond).

Two methods, both on chart points (see :mod:`armtrack.limits.chart`), both deterministic for a seed:

``paper``
    The seed paper's method: boundary points by overlapping angular sectors
    (:func:`armtrack.limits.boundary.stereoradian_boundary`), one primitive at their centre of
    mass, repeated subdivision of the worst primitive, cleaning, a final least-squares fit.

``guided`` (default)
    Also uses *every* sample, not only the boundary points: the samples are voxelised in the
    chart, gaps closed morphologically, the voxel centres labelled inside or outside; primitives
    seeded by a sphere packing are fitted by a logistic loss on the level; refinement rounds add
    primitives where inside vertices are missed; held-out vertices pick the round to keep.

How each works, and why: docs/limits_guided_fit.md. Both return a :class:`armtrack.limits.field.BlobField` and a JSON-friendly report, and report
progress (:class:`FitProgress`) once per round to an optional callback; the callback only
observes, the result is the same with or without one.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass as plain_dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from pydantic.dataclasses import dataclass

from armtrack.config import STRICT
from armtrack.limits.boundary import stereoradian_boundary
from armtrack.limits.field import BlobField, activations, blob_level

__all__ = [
    "FitProgress",
    "GuidedFitConfig",
    "PaperFitConfig",
    "ProgressCallback",
    "fit_guided",
    "fit_paper",
]

log = logging.getLogger(__name__)


@plain_dataclass(frozen=True)
class FitProgress:
    """Where a fit stands after one round (the first optimisation is round 0).

    Attributes:
        round: the round just finished: a refinement round (guided), a subdivision (paper), or
            the cleaning / final fit after them.
        max_rounds: the last round number the fit may reach (it can stop earlier).
        n_primitives: primitives of the surface fitted in that round.
        loss: the round's loss (guided: logistic loss; paper: energy), unitless.
    """

    round: int
    max_rounds: int
    n_primitives: int
    loss: float


#: Called with a :class:`FitProgress` once per round; it must not change the fit's tensors.
ProgressCallback = Callable[[FitProgress], None]


def _reporter(
    progress: ProgressCallback | None, max_rounds: int
) -> Callable[[int, int, float], None]:
    cb = progress

    def report(round_: int, n_primitives: int, loss: float) -> None:
        if cb is not None:
            cb(FitProgress(round_, max_rounds, int(n_primitives), float(loss)))

    return report


@dataclass(config=STRICT)
class PaperFitConfig:
    """Settings of the paper's fit (lengths in units of the chart ball's radius)."""

    n_sectors: int = 400
    """Angular sectors ("stereoradians") covering the sphere of directions."""
    sector_overlap: float = 1.5
    """Sector half-angle as a multiple of the sectors' mean angular spacing (>1: overlapping)."""
    alpha: float = 1e-3
    """Weight of the term against growing radii (mean e²)."""
    beta: float = 1e-3
    """Weight of the term against centres drifting from the centre of mass (mean |c − c̄|²)."""
    max_subdivisions: int = 12
    """Subdivision rounds (each replaces the worst primitive by 6 children)."""
    steps_per_round: int = 150
    """Adam steps after each subdivision."""
    final_steps: int = 300
    """Steps of the final least-squares fit after cleaning."""
    lr: float = 0.02
    """Adam learning rate (chart units per step)."""
    clean_max_radius: float = 1.0
    """Cleaning: drop primitives whose radius exceeds this."""
    clean_max_centre_distance: float = 1.0
    """Cleaning: drop primitives whose centre is farther than this from the centre of mass."""
    clean_min_points: int = 3
    """Cleaning: drop primitives that are the strongest at fewer boundary points than this."""
    rel_tol: float = 1e-3
    """Stop subdividing when the energy improves by less than this fraction."""


@dataclass(config=STRICT)
class GuidedFitConfig:
    """Settings of the guided fit (see the module docstring)."""

    grid: int = 64
    """Voxels along the longest side of the samples' bounding box."""
    pad_voxels: int = 4
    """Empty voxels around the bounding box."""
    closing_voxels: int = 4
    """Radius (voxels) of the morphological closing that bridges gaps in the samples."""
    min_voxel_spacing_ratio: float = 1.2
    """Voxels are at least this many times the samples' median nearest-neighbour distance."""
    band_voxels: int = 2
    """Vertices within this many voxels of the inside/outside boundary form the "band"."""
    max_band_vertices: int = 16000
    """Band vertices used in training (a random subset, reweighted, when there are more)."""
    max_far_vertices: int = 8000
    """Other (easy) vertices used in training, reweighted to stand for all of them."""
    max_samples: int = 5000
    """Samples used as inside points (a random subset when there are more; more samples make
    the result vary less with the seed)."""
    sample_weight: float = 0.5
    """Weight of the samples' loss relative to the vertices' loss."""
    sample_margin: float = 0.35
    """A sample counts as inside once its level exceeds ``−sample_margin`` (level units): the
    outermost samples are the noisiest, and asking ``g > 0`` of them pushes the surface past the
    data."""
    temperature: float = 6.0
    """Logistic scale on the level g (larger: a sharper inside/outside transition)."""
    alpha: float = 1e-4
    """Weight of the term against growing radii (mean e², chart units)."""
    beta: float = 1e-4
    """Weight of the term against centres drifting from the centre of mass."""
    init_coverage: float = 0.98
    """The sphere packing stops when this fraction of inside voxels is covered..."""
    max_init_primitives: int = 40
    """...or when it has placed this many primitives."""
    max_primitives: int = 100
    """Refinement never grows the model past this many primitives."""
    refine_rounds: int = 8
    """Rounds that add primitives where inside vertices are missed."""
    add_per_round: int = 6
    """Primitives added per refinement round."""
    steps: int = 250
    """Adam steps of the first optimisation."""
    refine_steps: int = 80
    """Adam steps after each refinement round."""
    lr: float = 0.02
    """Adam learning rate (chart units per step)."""
    validation_fraction: float = 0.15
    """Fraction of samples and vertices held out to choose the round to keep."""
    select_sample_weight: float = 0.0
    """Weight of the held-out samples' miss rate in the score that picks the round to keep (next
    to the held-out vertices' error). 0: vertices only — the miss rate rises as the surface
    tightens toward the truth, so counting it stops the refinement early."""
    clean_min_samples: int = 3
    """Cleaning: primitives whose sphere holds fewer samples than this are removed."""
    train_dtype: Literal["float32", "float64"] = "float32"
    """Precision of the optimisation (the result is stored in float64)."""


def _to_params(f: BlobField) -> tuple[torch.Tensor, torch.Tensor]:
    return f.centres.clone().requires_grad_(True), torch.log(f.radii).clone().requires_grad_(True)


def _adam(params: list[torch.Tensor], loss_fn: Any, steps: int, lr: float) -> float:
    opt = torch.optim.Adam(params, lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(steps, 1), eta_min=lr * 0.05)
    loss = torch.tensor(float("nan"))
    for _ in range(steps):
        opt.zero_grad(set_to_none=True)
        loss = loss_fn()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        return float(loss_fn())


# ----------------------------------------------------------------------------------------- paper


def fit_paper(
    points: torch.Tensor,
    cfg: PaperFitConfig,
    *,
    k: float = 5.0,
    iso: float = 1.0,
    unit: float = 1.0,
    progress: ProgressCallback | None = None,
) -> tuple[BlobField, dict[str, Any]]:
    """The paper's fit on chart points ``(n, 3)``; ``unit`` is the chart ball's radius.

    ``progress`` is called after the first fit, each subdivision and the final fit.
    """
    t0 = time.perf_counter()
    report_round = _reporter(progress, cfg.max_subdivisions + 1)
    x = points.to(torch.float64)
    cbar = x.mean(0)
    surf, _ = stereoradian_boundary(x, cbar, n_sectors=cfg.n_sectors, overlap=cfg.sector_overlap)
    r0 = torch.linalg.vector_norm(surf - cbar, dim=-1).mean()
    centres = cbar[None].clone()
    log_r = torch.log(r0)[None].clone()

    def energy(c: torch.Tensor, lr_: torch.Tensor) -> torch.Tensor:
        e = torch.exp(lr_)
        f = iso * torch.exp(blob_level(surf, c, e, k, iso))
        return (
            ((f - iso) ** 2).mean()
            + cfg.alpha * (e * e).mean()
            + cfg.beta * ((c - cbar) ** 2).sum(-1).mean()
        )

    def optimise(
        c: torch.Tensor, lr_: torch.Tensor, steps: int
    ) -> tuple[torch.Tensor, torch.Tensor, float]:
        c = c.clone().requires_grad_(True)
        lr_ = lr_.clone().requires_grad_(True)
        val = _adam([c, lr_], lambda: energy(c, lr_), steps, cfg.lr)
        return c.detach(), lr_.detach(), val

    centres, log_r, e_now = optimise(centres, log_r, cfg.steps_per_round)
    history = [e_now]
    report_round(0, centres.shape[0], e_now)
    offsets = torch.cat((torch.eye(3), -torch.eye(3))).to(x)
    for _ in range(cfg.max_subdivisions):
        with torch.no_grad():
            e = torch.exp(log_r)
            a = activations(surf, centres, e, k)
            f = iso * torch.exp(torch.logsumexp(a, -1) - math.log(iso))
            owner = a.argmax(-1)
            err = torch.zeros(centres.shape[0], dtype=x.dtype).index_add_(0, owner, (f - iso) ** 2)
            worst = int(err.argmax())
        kids_c = centres[worst] + 0.5 * e[worst] * offsets
        kids_r = torch.full((6,), float(log_r[worst] + math.log(0.5)), dtype=x.dtype)
        keep = torch.arange(centres.shape[0]) != worst
        cand_c = torch.cat((centres[keep], kids_c))
        cand_r = torch.cat((log_r[keep], kids_r))
        cand_c, cand_r, e_new = optimise(cand_c, cand_r, cfg.steps_per_round)
        history.append(e_new)
        report_round(len(history) - 1, cand_c.shape[0], e_new)
        if e_new > e_now * (1 - cfg.rel_tol):
            break
        centres, log_r, e_now = cand_c, cand_r, e_new
    n_before = centres.shape[0]
    with torch.no_grad():
        e = torch.exp(log_r)
        a = activations(surf, centres, e, k)
        owner_counts = torch.bincount(a.argmax(-1), minlength=centres.shape[0])
        dist = torch.linalg.vector_norm(centres - cbar, dim=-1)
        keep = (e <= cfg.clean_max_radius * unit) & (dist <= cfg.clean_max_centre_distance * unit)
        keep &= owner_counts >= cfg.clean_min_points
        if not bool(keep.any()):
            keep = owner_counts == owner_counts.max()
    centres, log_r = centres[keep], log_r[keep]
    centres, log_r, e_final = optimise(centres, log_r, cfg.final_steps)
    report_round(cfg.max_subdivisions + 1, centres.shape[0], e_final)
    field = BlobField(centres, torch.exp(log_r), k, iso)
    report = {
        "method": "paper",
        "boundary_points": int(surf.shape[0]),
        "primitives_before_cleaning": int(n_before),
        "primitives": field.n_primitives,
        "energy_history": history,
        "final_energy": e_final,
        "seconds": time.perf_counter() - t0,
    }
    return field, report


# ---------------------------------------------------------------------------------------- guided


def _dilate(m: torch.Tensor, r: int) -> torch.Tensor:
    if r <= 0:
        return m
    return F.max_pool3d(m[None, None].float(), 2 * r + 1, stride=1, padding=r)[0, 0] > 0.5


def _erode(m: torch.Tensor, r: int) -> torch.Tensor:
    return ~_dilate(~m, r)


def _flood_outside(free: torch.Tensor) -> torch.Tensor:
    """Voxels of ``free`` reachable from the grid's border through ``free`` (6-connected)."""
    out = torch.zeros_like(free)
    out[0], out[-1], out[:, 0], out[:, -1], out[:, :, 0], out[:, :, -1] = (True,) * 6
    out &= free
    kernel = torch.zeros(1, 1, 3, 3, 3)
    kernel[0, 0, 1, 1, :] = kernel[0, 0, 1, :, 1] = kernel[0, 0, :, 1, 1] = 1
    while True:
        grown = (F.conv3d(out[None, None].float(), kernel, padding=1)[0, 0] > 0.5) & free
        if bool((grown == out).all()):
            return out
        out = grown


def _distance_layers(inside: torch.Tensor, max_layers: int = 64) -> torch.Tensor:
    """Chessboard-ish distance (in voxels) of inside voxels to the outside, by repeated erosion."""
    dist = torch.zeros(inside.shape, dtype=torch.float32)
    cur = inside.clone()
    for _ in range(max_layers):
        if not bool(cur.any()):
            break
        dist += cur.float()
        cur = _erode(cur, 1)
    return dist


def _closed_occupancy(x: torch.Tensor, cfg: GuidedFitConfig) -> dict[str, torch.Tensor]:
    lo_s, hi_s = x.min(0).values, x.max(0).values
    h = float((hi_s - lo_s).max()) / max(cfg.grid - 1, 1)
    # Sparse data: voxels no smaller than the samples' typical spacing, or nothing connects.
    sub = x[torch.randperm(x.shape[0], generator=torch.Generator().manual_seed(0))[:2000]]
    nn = torch.cdist(sub, x).topk(2, largest=False).values[:, 1]
    h = max(h, cfg.min_voxel_spacing_ratio * float(nn.median()), 1e-6)
    pad = cfg.pad_voxels + cfg.closing_voxels
    lo = lo_s - pad * h
    dims = (torch.ceil((hi_s - lo_s) / h).long() + 1 + 2 * pad).tolist()
    idx = torch.floor((x - lo) / h).long()
    for d in range(3):
        idx[:, d].clamp_(0, dims[d] - 1)
    occ = torch.zeros(dims, dtype=torch.bool)
    occ[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    dil = _dilate(occ, cfg.closing_voxels)
    filled = ~_flood_outside(~dil)
    closed = _erode(filled, cfg.closing_voxels) | occ
    return {"closed": closed, "lo": lo, "h": torch.tensor(h), "occupied": occ}


def _sphere_packing(
    closed: torch.Tensor, lo: torch.Tensor, h: float, cfg: GuidedFitConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    dist = _distance_layers(closed)
    grid = torch.stack(torch.meshgrid(*[torch.arange(s) for s in closed.shape], indexing="ij"), -1)
    centres_vox = (grid.reshape(-1, 3).double() + 0.5) * h + lo
    dflat = dist.reshape(-1).double()
    inside = closed.reshape(-1)
    covered = torch.zeros_like(inside)
    n_inside = int(inside.sum())
    cs, rs = [], []
    while len(cs) < cfg.max_init_primitives:
        cand = torch.where(inside & ~covered, dflat, torch.zeros_like(dflat))
        j = int(cand.argmax())
        if cand[j] <= 0:
            break
        r = max(float(cand[j]) * h, 1.5 * h)
        c = centres_vox[j]
        cs.append(c)
        rs.append(r)
        covered |= ((centres_vox - c) ** 2).sum(-1) <= r * r
        if float((covered & inside).sum()) >= cfg.init_coverage * n_inside:
            break
    return torch.stack(cs), torch.tensor(rs, dtype=torch.float64)


def fit_guided(
    points: torch.Tensor,
    cfg: GuidedFitConfig,
    *,
    k: float = 5.0,
    iso: float = 1.0,
    seed: int = 0,
    progress: ProgressCallback | None = None,
) -> tuple[BlobField, dict[str, Any]]:
    """The guided fit on chart points ``(n, 3)`` (see the module docstring).

    ``progress`` is called after the first optimisation, each refinement round and the cleaning.
    """
    t0 = time.perf_counter()
    report_round = _reporter(progress, cfg.refine_rounds + 1)
    gen = torch.Generator().manual_seed(seed)
    x = points.to(torch.float64)
    cbar = x.mean(0)
    occ = _closed_occupancy(x, cfg)
    h = float(occ["h"])
    vin = occ["closed"]
    lo = occ["lo"]
    # Labels at voxel centres: voxel (i, j, l) is centred at lo + (i, j, l + 0.5) * h.
    boundary = _dilate(vin, cfg.band_voxels) & _dilate(~vin, cfg.band_voxels)
    flat_in = vin.reshape(-1)
    flat_band = boundary.reshape(-1)
    n_vert = flat_in.numel()
    band_ids = torch.nonzero(flat_band).flatten()
    far_ids = torch.nonzero(~flat_band).flatten()
    band_ids = band_ids[torch.randperm(band_ids.numel(), generator=gen)[: cfg.max_band_vertices]]
    far_take = far_ids[torch.randperm(far_ids.numel(), generator=gen)[: cfg.max_far_vertices]]
    weights = torch.zeros(n_vert, dtype=torch.float64)
    weights[band_ids] = int(flat_band.sum()) / max(band_ids.numel(), 1)
    weights[far_take] = far_ids.numel() / max(far_take.numel(), 1)
    ids = torch.cat((band_ids, far_take))
    ii = torch.stack(torch.unravel_index(ids, vin.shape), -1).double()
    vx = lo + (ii + 0.5) * h
    vy = flat_in[ids].double() * 2 - 1
    vw = weights[ids]
    # Hold out vertices and samples for validation.
    perm = torch.randperm(ids.numel(), generator=gen)
    n_val = int(cfg.validation_fraction * ids.numel())
    v_val, v_tr = perm[:n_val], perm[n_val:]
    sp = torch.randperm(x.shape[0], generator=gen)
    s_val_n = int(cfg.validation_fraction * x.shape[0])
    s_val = x[sp[:s_val_n]]
    s_tr = x[sp[s_val_n:]][: cfg.max_samples]

    c0, r0 = _sphere_packing(occ["closed"], lo, h, cfg)
    dt = torch.float32 if cfg.train_dtype == "float32" else torch.float64
    vx, vy, vw, s_tr, s_val, cbar = (t.to(dt) for t in (vx, vy, vw, s_tr, s_val, cbar))
    c0, r0 = c0.to(dt), r0.to(dt)

    def loss_fn(c: torch.Tensor, lr_: torch.Tensor) -> torch.Tensor:
        e = torch.exp(lr_)
        gv = blob_level(vx[v_tr], c, e, k, iso)
        lv = (F.softplus(-cfg.temperature * vy[v_tr] * gv) * vw[v_tr]).sum() / vw[v_tr].sum()
        gs = blob_level(s_tr, c, e, k, iso)
        ls = F.softplus(-cfg.temperature * (gs + cfg.sample_margin)).mean()
        reg = cfg.alpha * (e * e).mean() + cfg.beta * ((c - cbar) ** 2).sum(-1).mean()
        return lv + cfg.sample_weight * ls + reg

    def validation(c: torch.Tensor, e: torch.Tensor) -> tuple[float, float]:
        with torch.no_grad():
            gv = blob_level(vx[v_val], c, e, k, iso)
            wrong_v = ((gv >= 0) != (vy[v_val] > 0)).double()
            err_v = float((wrong_v * vw[v_val]).sum() / vw[v_val].sum())
            miss_s = float((blob_level(s_val, c, e, k, iso) < 0).double().mean())
        return err_v, miss_s

    def optimise(
        c: torch.Tensor, lr_: torch.Tensor, steps: int
    ) -> tuple[torch.Tensor, torch.Tensor, float]:
        c = c.clone().requires_grad_(True)
        lr_ = lr_.clone().requires_grad_(True)
        val = _adam([c, lr_], lambda: loss_fn(c, lr_), steps, cfg.lr)
        return c.detach(), lr_.detach(), val

    def score(ev: float, ms: float) -> float:  # picks the round to keep
        return ev + cfg.select_sample_weight * ms

    centres, log_r, loss = optimise(c0, torch.log(r0), cfg.steps)
    best = (centres, log_r)
    ev, ms = validation(centres, torch.exp(log_r))
    best_score = score(ev, ms)
    history: list[dict[str, float]] = [
        {
            "primitives": centres.shape[0],
            "loss": loss,
            "val_vertex_error": ev,
            "val_sample_miss": ms,
        }
    ]
    report_round(0, centres.shape[0], loss)
    for round_ in range(1, cfg.refine_rounds + 1):
        if centres.shape[0] + 1 > cfg.max_primitives:
            break
        with torch.no_grad():
            e = torch.exp(log_r)
            g = blob_level(vx[v_tr], centres, e, k, iso)
            miss = (vy[v_tr] > 0) & (g < 0)
        if not bool(miss.any()):
            break
        pts = vx[v_tr][miss]
        # Farthest-point sampling among the missed inside vertices.
        n_add = min(cfg.add_per_round, cfg.max_primitives - centres.shape[0], pts.shape[0])
        chosen = [int(torch.argmin(g[miss]))]
        d = ((pts - pts[chosen[0]]) ** 2).sum(-1)
        for _ in range(n_add - 1):
            j = int(d.argmax())
            chosen.append(j)
            d = torch.minimum(d, ((pts - pts[j]) ** 2).sum(-1))
        add_c = pts[chosen]
        add_r = torch.full((len(chosen),), math.log(2.0 * h), dtype=dt)
        centres, log_r, loss = optimise(
            torch.cat((centres, add_c)), torch.cat((log_r, add_r)), cfg.refine_steps
        )
        ev, ms = validation(centres, torch.exp(log_r))
        history.append(
            {
                "primitives": centres.shape[0],
                "loss": loss,
                "val_vertex_error": ev,
                "val_sample_miss": ms,
            }
        )
        report_round(round_, centres.shape[0], loss)
        if score(ev, ms) < best_score - 1e-4:
            best_score, best = score(ev, ms), (centres, log_r)
    centres, log_r = best
    # Cleaning, as in the paper: primitives that hold (almost) no sample are islands the data
    # never supported (e.g. near the chart's rim, where few vertices are labelled): drop them
    # and refit briefly; keep the cleaned model unless validation gets clearly worse.
    with torch.no_grad():
        xd = x.to(dt)
        counts = torch.zeros(centres.shape[0], dtype=torch.long)
        e = torch.exp(log_r)
        for s0 in range(0, xd.shape[0], 8192):
            d2 = torch.cdist(xd[s0 : s0 + 8192], centres) ** 2
            counts += (d2 <= (e * e)[None]).sum(0)
    keep = counts >= cfg.clean_min_samples
    n_removed = int((~keep).sum())
    if n_removed and bool(keep.any()):
        c2, r2, loss2 = optimise(centres[keep], log_r[keep], cfg.refine_steps)
        ev2, ms2 = validation(c2, torch.exp(r2))
        history.append(
            {
                "primitives": c2.shape[0],
                "loss": loss2,
                "val_vertex_error": ev2,
                "val_sample_miss": ms2,
                "cleaned": n_removed,
            }
        )
        report_round(cfg.refine_rounds + 1, c2.shape[0], loss2)
        if score(ev2, ms2) <= best_score + 0.005:
            centres, log_r = c2, r2
    field = BlobField(centres.double(), torch.exp(log_r.double()), k, iso)
    report = {
        "method": "guided",
        "grid_voxel": h,
        "grid_shape": list(occ["closed"].shape),
        "occupied_voxels": int(occ["occupied"].sum()),
        "closed_voxels": int(occ["closed"].sum()),
        "training_vertices": int(v_tr.numel()),
        "initial_primitives": int(c0.shape[0]),
        "primitives": field.n_primitives,
        "rounds": history,
        "seconds": time.perf_counter() - t0,
    }
    return field, report
