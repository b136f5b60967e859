"""Body sizes from the sequence itself: a calibration stage before tracking.

Nothing about the body is read from the scene. Starting from the anthropometric prior's mean
(:func:`armtrack.tracker.fitting.upper_body.anthropometric_prior`, a stature of
``stature_mm``), the first ``frames`` frames (every ``stride``-th) are tracked
(:class:`armtrack.tracker.fitting.upper_track.UpperBodyTracker`, searched on the first), then
``rounds`` times, L-BFGS (``lbfgs_iter`` iterations) on the sizes and the frames' poses together: the mean over the frames of the fit's
objective (:func:`armtrack.tracker.fitting.upper_fit.evaluate_upper_body`: data terms and,
with ``use_limits``, the priors; differentiable in the size vector and the poses) plus
``prior_weight · Σ ((s − mean) / sd)²``; the sizes are then clamped into
:func:`~armtrack.tracker.fitting.upper_body.size_bounds`. Alternating a size step with poses
held and a pose step with sizes held converges slowly, since a longer segment and a turned joint
explain the same points. Last, each frame's pose is refitted by Levenberg–Marquardt at the final
sizes.

Failure modes: frames in which some segment is never seen apart (an arm that stays straight and
hanging, say) leave its lengths to the prior (``observed`` lists the sizes that moved from the
prior by at least a tenth of their standard deviation); the model's shapes are not the body's
(capsules for tapered limbs, a slab for a hand with a thumb), so the sizes that fit it best are
the model's, not the body's measures (the README gives the size errors measured); a first frame searched wrongly calibrates
sizes to a wrong pose (check ``unexplained``, the share of points the final fit leaves
unexplained).

Example:
    >>> CalibrationConfig().frames, CalibrationConfig().rounds
    (12, 2)
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from pydantic import Field
from pydantic.dataclasses import dataclass as pydantic_dataclass

from armtrack.config import STRICT
from armtrack.tracker.fitting.upper_body import (
    SIZE_NAMES,
    UpperBodySizes,
    anthropometric_prior,
    prior_residuals,
    size_bounds,
    sizes_from_tensor,
)
from armtrack.tracker.fitting.upper_fit import evaluate_upper_body, fit_upper_body
from armtrack.tracker.fitting.upper_kinematics import (
    pack_params,
    unpack_params,
)
from armtrack.tracker.fitting.upper_track import (
    UpperBodyTracker,
    UpperFramePose,
    UpperTrackConfig,
    prepare_points,
)

__all__ = ["CalibrationConfig", "CalibrationResult", "calibrate_sizes"]


@pydantic_dataclass(config=STRICT)
class CalibrationConfig:
    """How body sizes are estimated from the first frames (lengths in mm)."""

    enabled: bool = True
    """Off: track with the prior's mean sizes."""
    frames: int = Field(12, ge=1)
    """Frames used (from the first tracked one, every ``stride``-th)."""
    stride: int = Field(2, ge=1)
    """Step between the frames used."""
    rounds: int = Field(2, ge=1)
    """Joint optimisations of sizes and poses (each restarted at the last one's answer)."""
    stature_mm: float = Field(1750.0, ge=1200.0, le=2200.0)
    """Stature the prior's means are scaled to (:func:`anthropometric_prior`)."""
    prior_weight: float = Field(0.002, ge=0.0)
    """Weight of the prior's ``Σ ((s − mean) / sd)²`` against the frames' mean objective."""
    lbfgs_iter: int = Field(60, ge=1)
    """L-BFGS iterations per round."""


@dataclass(frozen=True)
class CalibrationResult:
    """What :func:`calibrate_sizes` found.

    Attributes:
        sizes: the estimated sizes.
        prior_sizes: the prior's mean (the start).
        frames: the frames used.
        poses: the calibration frames' final poses (with the estimated sizes).
        history: per round ``{"data": mean objective over the frames, "prior": Σ squared prior
            residuals}`` after the round.
        observed: names of the sizes that moved from the prior by at least a tenth of its sd.
        time_s: seconds.
    """

    sizes: UpperBodySizes
    prior_sizes: UpperBodySizes
    frames: tuple[int, ...]
    poses: tuple[UpperFramePose, ...]
    history: tuple[dict[str, float], ...]
    observed: tuple[str, ...]
    time_s: float

    def to_dict(self) -> dict[str, Any]:
        from armtrack.config import config_to_dict

        return {
            "sizes": config_to_dict(self.sizes),
            "prior_sizes": config_to_dict(self.prior_sizes),
            "frames": list(self.frames),
            "history": list(self.history),
            "observed": list(self.observed),
            "unexplained": [p.unexplained for p in self.poses],
            "time_s": self.time_s,
        }


def calibrate_sizes(
    clouds: Sequence[tuple[int, np.ndarray]],
    track_cfg: UpperTrackConfig | None = None,
    cfg: CalibrationConfig | None = None,
    limits: Any | None = None,
    *,
    viewpoints_mm: np.ndarray | None = None,
) -> CalibrationResult:
    """Estimate the body sizes from clouds ``(frame, points (N, 3) world mm)`` (background
    removed), in tracking order; uses ``cfg.frames`` of them every ``cfg.stride``-th.

    Raises:
        ValueError: no clouds.
    """
    t0 = time.perf_counter()
    track_cfg = UpperTrackConfig() if track_cfg is None else track_cfg
    cfg = CalibrationConfig() if cfg is None else cfg
    chosen = list(clouds)[:: cfg.stride][: cfg.frames]
    if not chosen:
        raise ValueError("calibrate_sizes: expected at least one cloud, got none")
    prior = anthropometric_prior(cfg.stature_mm)
    mean = torch.as_tensor(prior.mean, dtype=torch.float64)
    sd = torch.as_tensor(prior.sd, dtype=torch.float64)
    lo, hi = size_bounds()
    sizes = mean.clone().clamp(lo, hi)
    tracker = UpperBodyTracker(sizes, track_cfg, limits, viewpoints_mm=viewpoints_mm)
    recs = [tracker.step(f, p) for f, p in chosen]
    pts = [torch.as_tensor(prepare_points(p, track_cfg, f), dtype=torch.float64) for f, p in chosen]
    keep = [i for i, r in enumerate(recs) if r.status in ("ok", "reinit")]
    params = {i: recs[i].params for i in keep}
    view = None if viewpoints_mm is None else torch.as_tensor(viewpoints_mm, dtype=torch.float64)
    history: list[dict[str, float]] = []
    fit_limits = limits if track_cfg.fit.use_limits else None
    fit_cfg = track_cfg.fit
    for _ in range(cfg.rounds if keep else 0):
        # sizes and the frames' poses together (alternating the two converges slowly: a
        # longer upper arm and a turned shoulder explain the same points)
        refs = {i: params[i].shoulder_q.detach()[None] for i in keep}
        # L-BFGS on scaled unknowns: sizes in prior standard deviations, thorax translations
        # in centimetres (their gradients are then of one order with the angles')
        us = {
            i: (pack_params(params[i][None], refs[i]) / _X_SCALE).detach().requires_grad_(True)
            for i in keep
        }
        z = ((sizes - mean) / sd).requires_grad_(True)
        opt = torch.optim.LBFGS(
            [z, *us.values()],
            max_iter=cfg.lbfgs_iter,
            line_search_fn="strong_wolfe",
            tolerance_change=1e-9,
        )

        def objective(
            s: torch.Tensor, xs: dict[int, torch.Tensor], refs: dict[int, torch.Tensor]
        ) -> tuple[torch.Tensor, torch.Tensor]:
            """Mean over frames of the fit's objective, and the prior's term."""
            total = sum(
                sum(
                    evaluate_upper_body(
                        pts[i],
                        unpack_params(xs[i], refs[i]),
                        s,
                        fit_limits,
                        fit_cfg,
                        viewpoints_mm=view,
                    ).values()
                ).sum()
                for i in keep
            ) / len(keep)
            return total, cfg.prior_weight * (prior_residuals(s, prior) ** 2).sum()

        def closure(
            z: torch.Tensor = z,
            us: dict[int, torch.Tensor] = us,
            refs: dict[int, torch.Tensor] = refs,
            opt: torch.optim.LBFGS = opt,
        ) -> torch.Tensor:
            opt.zero_grad()
            xs = {i: u * _X_SCALE for i, u in us.items()}
            data, pri = objective(mean + sd * z, xs, refs)
            loss = data + pri
            loss.backward()
            return loss

        opt.step(closure)
        sizes = (mean + sd * z.detach()).clamp(lo, hi)
        xs = {i: u.detach() * _X_SCALE for i, u in us.items()}
        with torch.no_grad():
            data, pri = objective(sizes, xs, refs)
            history.append(
                {"data": float(data), "prior": float(pri / max(cfg.prior_weight, 1e-30))}
            )
        for i in keep:
            params[i] = unpack_params(xs[i], refs[i])[0]
    for i in keep:  # the poses converged at the final sizes
        res = fit_upper_body(
            pts[i], params[i][None], sizes, fit_limits, fit_cfg, viewpoints_mm=view
        )
        params[i] = res.params[0]
    final = UpperBodyTracker(sizes, track_cfg, limits, viewpoints_mm=viewpoints_mm)
    poses = []
    for i, (f, p) in enumerate(chosen):
        if i in params:
            final.last, final.need_search = params[i], False
        poses.append(final.step(f, p))
    moved = (sizes - mean).abs() / sd
    observed = tuple(n for n, m in zip(SIZE_NAMES, moved.tolist(), strict=True) if m >= 0.1)
    return CalibrationResult(
        sizes=sizes_from_tensor(sizes),
        prior_sizes=sizes_from_tensor(mean.clamp(lo, hi)),
        frames=tuple(int(f) for f, _ in chosen),
        poses=tuple(poses),
        history=tuple(history),
        observed=observed,
        time_s=time.perf_counter() - t0,
    )


#: Scale of the packed pose vector's entries in the joint optimisation (translations in cm).
_X_SCALE = torch.tensor([1.0] * 3 + [10.0] * 3 + [1.0] * 10, dtype=torch.float64)
