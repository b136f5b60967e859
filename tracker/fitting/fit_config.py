"""How one frame's arm is fitted: :class:`FitConfig` (the ``fit:`` section of a track config) and
the prior switch :class:`Prior`.

The lowest module of the fit: the surface, the objective and the solver all read it.

Example:
    >>> cfg = FitConfig(prior="shoulder")
    >>> cfg.prior is Prior.SHOULDER, cfg.prior.uses_shoulder, cfg.prior.uses_elbow
    (True, True, False)
"""

from __future__ import annotations

from enum import StrEnum
from typing import Literal

from pydantic import Field
from pydantic.dataclasses import dataclass as pydantic_dataclass

from armtrack.config import STRICT

__all__ = ["PRIOR_MODES", "FitConfig", "Prior"]


class Prior(StrEnum):
    """Which priors a fit uses: the ``fit.prior`` values (``armtrack track --prior``).

    A string enum: a member equals, hashes and prints as its spelling (``Prior.BOTH == "both"``),
    so configs, overrides and results keep the plain words.
    """

    NONE = "none"
    """The unconstrained fit (``armtrack track --no-limits``)."""
    ELBOW = "elbow"
    """The elbow range only."""
    SHOULDER = "shoulder"
    """The shoulder joint-limit field only (needs a joint-limit model)."""
    BOTH = "both"
    """The shoulder joint-limit field and the elbow range (needs a joint-limit model)."""

    @property
    def uses_shoulder(self) -> bool:
        """The shoulder prior is on (a joint-limit model is needed)."""
        return self in (Prior.SHOULDER, Prior.BOTH)

    @property
    def uses_elbow(self) -> bool:
        """The elbow range is on."""
        return self in (Prior.ELBOW, Prior.BOTH)


#: Prior ablations: which of the shoulder prior and the elbow range are on.
PRIOR_MODES = tuple(p.value for p in (Prior.NONE, Prior.ELBOW, Prior.SHOULDER, Prior.BOTH))


@pydantic_dataclass(config=STRICT)
class FitConfig:
    """How one frame is fitted (lengths in mm, angles in degrees)."""

    prior: Prior = Prior.BOTH
    """Which priors are on: ``both`` (shoulder joint-limit field and elbow range), ``shoulder``,
    ``elbow`` or ``none`` (the unconstrained fit; ``armtrack track --no-limits``). Test it with
    ``prior.uses_shoulder`` / ``prior.uses_elbow``."""
    shoulder_weight: float = Field(1.0, ge=0.0)
    """Weight of ``model.penalty(q)`` (≈ radians² outside the learned range)."""
    elbow_weight: float = Field(10.0, ge=0.0)
    """Weight of the elbow-range penalty (radians² outside ``[elbow_min_deg, elbow_max_deg]``)."""
    elbow_min_deg: float = 0.0
    """Smallest elbow flexion of the elbow range (0: straight)."""
    elbow_max_deg: float = 150.0
    """Largest elbow flexion of the elbow range."""
    clamp: bool = True
    """With a prior on, clamp each frame's result into the valid set after the fit: the elbow into
    its range and, with ``clamp_shoulder``, the shoulder by ``model.project`` (the paper's clamp;
    valid orientations are left unchanged). The next frame starts from the clamped pose."""
    clamp_shoulder: bool = False
    """Also clamp the shoulder (with ``clamp``). Off by default: the shoulder field alone keeps
    the twist right, while the clamp moves the fitted shoulder away from the data on frames near
    the limit and costs iterations in the next frame (``benchmarks/bench_track.py`` compares)."""
    hand: Literal["capsule", "ellipsoid", "none"] = "capsule"
    """Hand model of the data term: a round capsule along the forearm (default), the renderer's
    flat ellipsoid, or none. The flat ellipsoid would make the upper arm's twist visible through
    the hand's facing even with a straight elbow — in the synthetic scenes only: a real hand turns
    with the forearm's pronation and the wrist, independently of the humerus, so the tracker does
    not read the shoulder's twist from it."""
    robust: Literal["geman_mcclure", "huber", "truncated"] = "geman_mcclure"
    """Robust kernel of both data terms (each bounded by 1 per point, except Huber)."""
    robust_scale_mm: float = Field(25.0, gt=0.0)
    """Scale σ of the robust kernel, mm."""
    model_to_data_weight: float = Field(0.0, ge=0.0)
    """Weight of the model → data term (0 disables it)."""
    model_samples_per_segment: int = Field(96, ge=8)
    """Surface samples per capsule (upper arm, forearm) for the model → data term."""
    visible_cos: float = 0.2
    """A surface sample counts as visible when the cosine between its normal and the direction to
    some camera exceeds this (no occlusion test)."""
    reach_margin_mm: float = Field(120.0, ge=0.0)
    """Points farther than arm length + hand + this from the shoulder are dropped."""
    torso_margin_mm: float = Field(15.0, ge=0.0)
    """Points within this distance of the torso surface are torso points and dropped."""
    crop_margin_mm: float = Field(120.0, gt=0.0)
    """With a warm start, points farther than this from the predicted arm surface are dropped."""
    max_points: int = Field(1000, ge=10)
    """Cloud points used per frame (a seeded random subset when there are more)."""
    min_points: int = Field(60, ge=1)
    """Fewer arm points than this: status ``no_data`` (the previous pose is carried over)."""
    max_iter: int = Field(12, ge=1)
    """Levenberg–Marquardt iterations per frame (each: one Jacobian, one or more trial steps)."""
    lm_lambda: float = Field(1e-3, gt=0.0)
    """Initial Levenberg–Marquardt damping (relative to the Gauss–Newton Hessian's diagonal)."""
    lm_min_diag: float = Field(1e-3, ge=0.0)
    """Floor of the damping's diagonal, as a fraction of its largest entry (Marquardt scaling):
    keeps an unobservable direction — the twist of a straight arm — from taking noise-driven jumps."""
    tolerance_cost: float = Field(1e-4, gt=0.0)
    """Converged when an accepted step lowers the objective by less than this fraction."""
    tolerance_step_rad: float = Field(1e-5, gt=0.0)
    """Converged when the step's largest entry (radians) falls below this."""
    diverged_data_cost: float = Field(0.6, gt=0.0)
    """A fit whose data cost (mean robust value per point) stays above this has lost the arm:
    status ``diverged``; the tracker re-initialises the next frame by search."""
    straight_below_deg: float = Field(15.0, ge=0.0)
    """When the previous frame's elbow is within this of straight (its twist was barely
    observable), the tracker also starts the fit from the warm start turned by
    ``straight_twists_deg`` about the upper arm (see :func:`armtrack.tracker.fitting.sequence.track_clouds`)."""
    straight_twists_deg: tuple[float, ...] = (90.0, -90.0)
    """Extra twist hypotheses near a straight elbow, degrees (empty: none)."""
    straight_twist_fractions: tuple[float, ...] = (1.0,)
    """With the shoulder prior on, an extra twist start outside the learned range is turned back
    toward the warm start to the first of these fractions of its twist that lies inside, and
    dropped when none does: impossible poses are not tried (without the prior: the full twist).
    The default drops them: starts turned back to the boundary (e.g. with
    ``(1.0, 0.75, 0.5, 0.25)``) give the same tracks for more fit time (they crawl along the
    boundary)."""
    tie_tolerance: float = Field(1e-3, ge=0.0)
    """Another hypothesis replaces the warm start only when its objective is lower by more than
    this fraction (a pose and its half-turned twin are a tie: the track keeps its branch)."""
    init: Literal["auto", "truth", "search"] = "auto"
    """First-frame initialisation: ``truth`` (the scene's true pose of the first frame), ``search``
    (:func:`armtrack.tracker.fitting.arm_fit.search_initial_pose`), ``auto``: truth when the scene has it, else search.
    Re-initialisations after a divergence always search."""
    search_elevations_deg: tuple[float, ...] = (20.0, 50.0, 80.0, 110.0, 140.0)
    """Search grid: upper-arm elevations (from hanging)."""
    search_planes_deg: tuple[float, ...] = (-90.0, -45.0, 0.0, 45.0, 90.0, 135.0)
    """Search grid: planes of elevation (0 sideways, 90 forward)."""
    search_twists_deg: tuple[float, ...] = (-135.0, -45.0, 45.0, 135.0)
    """Search grid: twists."""
    search_flexions_deg: tuple[float, ...] = (15.0, 60.0, 105.0)
    """Search grid: elbow flexions (the negative ones are the same surfaces as twist + 180°)."""
    search_keep: int = Field(6, ge=1)
    """Search: hypotheses refined by the optimiser after scoring the grid."""
    search_max_iter: int = Field(30, ge=1)
    """Search: Levenberg–Marquardt iterations of the refinement (it starts far from the answer)."""
    seed: int = 0
    """Seed of the point subsampling (combined with the frame number)."""
