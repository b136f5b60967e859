"""The upper-body fit's priors as least-squares residuals, per arm: the shoulder's joint-limit
field (``relu`` of its scaled level, :meth:`armtrack.limits.model.JointLimitModel.penalty_residual`)
and the elbow and pronation ranges (hinge distances outside them), each weighted by the square root
of its weight in the fit's settings (:class:`PriorSettings`).
"""

from __future__ import annotations

import math
from typing import Protocol

import torch

from armtrack.limits.model import JointLimitModel
from armtrack.tracker.fitting.shoulder_prior import ShoulderPrior
from armtrack.tracker.fitting.upper_kinematics import UpperBodyParams

__all__ = [
    "PriorSettings",
    "prior_residuals",
    "range_residual",
    "shoulder_residual",
    "shoulder_residual_and_radius",
]


class PriorSettings(Protocol):
    """The settings the priors read (``UpperFitConfig`` of
    :mod:`armtrack.tracker.fitting.upper_objective` has them; weights unitless, angles degrees)."""

    use_limits: bool
    shoulder_prior: bool
    shoulder_weight: float
    elbow_weight: float
    pronation_weight: float
    elbow_min_deg: float
    elbow_max_deg: float
    pronation_min_deg: float
    pronation_max_deg: float


def range_residual(x: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """How far ``x`` (radians, any shape) lies outside ``[lo, hi]``: 0 inside."""
    return torch.relu(lo - x) + torch.relu(x - hi)


def shoulder_residual(q: torch.Tensor, limits: ShoulderPrior, cfg: PriorSettings) -> torch.Tensor:
    """The shoulder prior's weighted residuals ``(B, 2)`` of both arms' quaternions ``(B, 2, 4)``."""
    u = limits.penalty_residual(q.reshape(-1, 4), check=False)
    return math.sqrt(cfg.shoulder_weight) * u.reshape(q.shape[:-1])


def shoulder_residual_and_radius(
    q: torch.Tensor, limits: JointLimitModel, cfg: PriorSettings
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`shoulder_residual` and, from the same pass of the field, each arm's certified
    inside radius ``(B, 2)``, radians (:meth:`JointLimitModel.inside_radius_rad`)."""
    u, rad = limits.penalty_residual(q.reshape(-1, 4), check=False, return_inside_radius=True)
    return math.sqrt(cfg.shoulder_weight) * u.reshape(q.shape[:-1]), rad.reshape(q.shape[:-1])


def prior_residuals(
    params: UpperBodyParams,
    limits: ShoulderPrior | None,
    cfg: PriorSettings,
    *,
    shoulder: bool = True,
) -> dict[str, torch.Tensor]:
    """The priors' residuals ``(B, 2)`` per arm (square roots of the weighted penalties:
    ``shoulder`` when ``limits`` is given, ``elbow``, ``pronation``); none without
    ``cfg.use_limits``. ``params`` of batch ``(B,)``. ``shoulder=False`` gives the shoulder's
    residuals as zeros without evaluating the field: for poses certified inside it."""
    out: dict[str, torch.Tensor] = {}
    if not cfg.use_limits:
        return out
    if limits is not None and cfg.shoulder_prior:
        out["shoulder"] = (
            shoulder_residual(params.shoulder_q, limits, cfg)
            if shoulder
            else torch.zeros_like(params.elbow_rad)
        )
    elo, ehi = math.radians(cfg.elbow_min_deg), math.radians(cfg.elbow_max_deg)
    plo, phi = math.radians(cfg.pronation_min_deg), math.radians(cfg.pronation_max_deg)
    out["elbow"] = math.sqrt(cfg.elbow_weight) * range_residual(params.elbow_rad, elo, ehi)
    out["pronation"] = math.sqrt(cfg.pronation_weight) * range_residual(
        params.pronation_rad, plo, phi
    )
    return out
