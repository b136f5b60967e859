"""Fitting the articulated arm to one frame's point cloud, with the joint-limit field as a prior.

The model
---------
Per frame the unknowns are the shoulder rotation ``q`` (unit quaternion (w, x, y, z), real part
first, the upper-arm frame in the ISB thorax frame, as in :mod:`armtrack.limits.frames`) and the elbow
flexion ``β`` (radians, any sign). The torso pose ``T_world_thorax`` and the segment sizes
(:class:`armtrack.tracker.fitting.body.ArmBody`) are known. The optimiser moves a rotation vector ``δ`` (radians)
in the upper-arm frame about a reference ``q₀`` (the warm start): ``q = q₀ ⊗ exp(δ)``, so
``δ_x`` is a pure twist of the upper arm about itself. :func:`armtrack.tracker.fitting.kinematics.forward_kinematics`
poses the arm; its surface is the union of the upper-arm and forearm capsules and the hand
ellipsoid (:func:`surface_distance`).

The objective (:class:`ArmObjective`, one value per hypothesis of a batch)::

    E = mean_i ρ(d(p_i))                          data → model: signed distance of each cloud point
                                                  to the arm surface, robust kernel ρ ∈ [0, 1]
      + w_m · mean_j ρ(min_i |s_j − p_i|)         model → data: points s_j sampled on the capsules'
                                                  side facing a camera find a cloud point nearby
      + w_s · model.penalty(q)                    shoulder prior: 0 inside the joint-limit field,
                                                  ≈ (radians outside)² outside
      + w_e · (relu(β_min − β)² + relu(β − β_max)²)   elbow range (0°–150° by default), radians²

Which points: the cloud is cut to a ball around the shoulder that the arm can reach, points within
``torso_margin_mm`` of the known torso surface (ellipsoid, shoulder girdle, neck, head) are labelled
torso and dropped, and, when a warm start is given, points farther than ``crop_margin_mm`` from the
predicted arm are dropped; the rest is subsampled to ``max_points`` (:func:`select_arm_points`).

The optimiser (:func:`fit_arm`) is a batched Levenberg–Marquardt on the four parameters: robust
terms enter by iteratively reweighted least squares, the Jacobians of all residuals are forward
differences (the base point and four perturbations in one batched evaluation), the model → data correspondences are
re-found at every iteration (as in ICP), and a step is kept only where it lowers the true
objective. It converges in a handful of iterations and returns a :class:`FitResult` with a status
per hypothesis (``converged``, ``max_iter``, ``diverged``), the best and last objective and the
history. :func:`search_initial_pose` is the first-frame (and
re-initialisation) search: a grid of shoulder orientations × twists × flexions is scored by the
objective, the best few are refined as one batch, and the lowest objective wins.

What the shoulder prior costs: little more than nothing where it is 0. Its linearisation also
returns the model's certified inside radius (every orientation that close is inside,
:meth:`armtrack.limits.model.JointLimitModel.inside_radius_rad`), and while the elements' steps stay
within it :func:`fit_arm` neither linearises the prior nor evaluates it at the trial poses (both
exactly 0 there). Warm-started frames deep inside the range run at the unconstrained speed.

Why the inverted arm happens
----------------------------
Capsules are round, so ``(R · Rx(π), −β)`` — the upper arm turned 180° about itself and the elbow
bent backwards — puts every surface point exactly where ``(R, β)`` does (only the hinge axis
flips; the tracker's hand is a round capsule too, see ``FitConfig.hand``): the data term has two
equal minima in every frame. While the elbow is bent they are far apart and a warm-started fit
stays in the basin it is in. When the elbow is straight the twist is not observable at all (every
part is round about the same axis) and the two branches meet at ``β = 0``: the estimate's twist
wanders with the noise or stays where it was, while the true arm may keep twisting. When the elbow
bends again, a twist that is off by more than 90° makes the nearest solution the half-turned one,
and the fit follows it — with negative flexion, fitting the same points exactly, never corrected by
the data. The joint-limit prior breaks the tie: a half-turned shoulder lies far outside the
learned range (a penalty of order 1 against a data difference of 0), and the elbow range forbids
``β < 0``. Without the priors (``prior="none"``) the same optimiser, data, initialisation and
schedule are used, with only these two terms off (``benchmarks/bench_track.py`` has the
ablations) — and one use of the field outside the objective: with it, the extra twist starts
near a straight elbow that lie outside the learned range are turned back inside it
(``FitConfig.straight_twist_fractions``), impossible poses are not tried. A slightly bent elbow
is enough to see the twist in clean stereo clouds: at 5° the wrist is 23 mm off the upper arm's
axis, and the fit tracks the twist through it with or without priors; the trap needs a fully
straight elbow while the arm twists by more than 90° (the bundled ``sample_scenes/inverted_arm``).

Example:
    >>> import torch
    >>> from armtrack.tracker.fitting.body import ArmBody
    >>> from armtrack.tracker.fitting.kinematics import forward_kinematics
    >>> pose = forward_kinematics(torch.tensor([1.0, 0, 0, 0]), torch.tensor(0.5), ArmBody())
    >>> d = surface_distance(pose.elbow_mm[None], pose, ArmBody())
    >>> round(float(d), 1)  # the elbow centre lies one upper-arm radius inside the surface
    -45.0
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import torch
from armtrack.limits.rotations import (
    canonical_quaternion,
    quaternion_multiply,
)
from armtrack.tracker.fitting.body import ArmBody
from armtrack.tracker.fitting.kinematics import ArmPose, forward_kinematics
from armtrack.tracker.fitting.surface import (
    robust_kernel,
    select_arm_points,
    surface_distance,
    torso_distance,
)
from pydantic import Field
from pydantic.dataclasses import dataclass as pydantic_dataclass

from armtrack.config import STRICT

__all__ = [
    "PRIOR_MODES",
    "STATUSES",
    "ArmObjective",
    "FitConfig",
    "FitResult",
    "ObjectiveTerms",
    "ShoulderPrior",
    "fit_arm",
    "robust_kernel",
    "search_initial_pose",
    "select_arm_points",
    "surface_distance",
    "torso_distance",
]

log = logging.getLogger(__name__)

#: Per-element statuses of :class:`FitResult` (``no_data`` is set by the tracker for empty clouds).
STATUSES = ("converged", "max_iter", "diverged", "no_data")
#: Prior ablations: which of the shoulder prior and the elbow range are on.
PRIOR_MODES = ("none", "elbow", "shoulder", "both")


@pydantic_dataclass(config=STRICT)
class FitConfig:
    """How one frame is fitted (lengths in mm, angles in degrees)."""

    prior: Literal["none", "elbow", "shoulder", "both"] = "both"
    """Which priors are on: ``both`` (shoulder joint-limit field and elbow range), ``shoulder``,
    ``elbow`` or ``none`` (the unconstrained fit; ``armtrack track --no-limits``)."""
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
    """Also clamp the shoulder (with ``clamp``). Off by default: on the inverted-arm scene the
    shoulder field alone keeps the twist right, while the clamp moves the fitted shoulder away
    from the data on the frames near the limit (wrist error 5.4 vs 4.3 mm) and costs iterations
    in the next frame (252 vs 233)."""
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
    The default drops them: on the inverted arm, starts turned back to the boundary (e.g. with
    ``(1.0, 0.75, 0.5, 0.25)``) gave the same tracks for 1–2% more fit time (they crawl along
    the boundary)."""
    tie_tolerance: float = Field(1e-3, ge=0.0)
    """Another hypothesis replaces the warm start only when its objective is lower by more than
    this fraction (a pose and its half-turned twin are a tie: the track keeps its branch)."""
    init: Literal["auto", "truth", "search"] = "auto"
    """First-frame initialisation: ``truth`` (the scene's true pose of the first frame), ``search``
    (:func:`search_initial_pose`), ``auto``: truth when the scene has it, else search.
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


class ShoulderPrior:
    """The shoulder prior ``model.penalty(q)`` of a :class:`armtrack.limits.model.JointLimitModel`.

    A thin adapter over the model's unchecked fast path (``check=False``: no input validation, no
    synchronisation), which is what the fit's inner loop needs; the fit passes unit quaternions
    ``(B, 4)`` float64 (w, x, y, z) only. :meth:`signed_residual` is the penalty's residual
    before its ``relu``, whose forward differences tell the Levenberg–Marquardt step where the
    penalty starts (see :func:`fit_arm`).

    Args:
        model: the joint-limit model.
    """

    def __init__(self, model: object) -> None:
        self.model = model

    def residual(self, q: torch.Tensor) -> torch.Tensor:
        """``relu(−g / s)`` ``(B,)`` for unit quaternions ``q (B, 4)`` (w, x, y, z); penalty = its square."""
        return self.model.penalty_residual(q, check=False)  # type: ignore[attr-defined]

    def signed_residual(self, q: torch.Tensor) -> torch.Tensor:
        """``−g / s`` ``(B,)``: :meth:`residual` before the ``relu`` (negative inside)."""
        return self.model.penalty_residual(q, check=False, signed=True)  # type: ignore[attr-defined]

    def signed_residual_and_radius(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`signed_residual` and the model's certified inside radius ``(B,)`` (radians;
        :meth:`armtrack.limits.model.JointLimitModel.inside_radius_rad`) in one pass."""
        return self.model.penalty_residual(  # type: ignore[attr-defined,no-any-return]
            q, check=False, signed=True, return_inside_radius=True
        )

    def __call__(self, q: torch.Tensor) -> torch.Tensor:
        return self.model.penalty(q, check=False)  # type: ignore[attr-defined]


@dataclass(frozen=True)
class ObjectiveTerms:
    """The objective's terms per hypothesis, each ``(B,)`` (unweighted data terms, weighted priors).

    Attributes:
        total: the value minimised.
        data: mean robust data → model cost per point.
        model_to_data: mean robust model → data cost per visible surface sample (0 when off).
        shoulder_prior: ``shoulder_weight · model.penalty(q)`` (0 when off).
        elbow_prior: ``elbow_weight · elbow-range penalty`` (0 when off).
        pose: the posed arm, batch ``(B,)``.
        shoulder_inside_rad: ``(B,)`` the model's certified inside radius around each shoulder
            orientation (radians; the prior is exactly 0 within it), or ``None`` where the
            prior was not evaluated (off, or skipped as certified).
    """

    total: torch.Tensor
    data: torch.Tensor
    model_to_data: torch.Tensor
    shoulder_prior: torch.Tensor
    elbow_prior: torch.Tensor
    pose: ArmPose
    shoulder_inside_rad: torch.Tensor | None = None

    def __getitem__(self, index: object) -> ObjectiveTerms:
        rad = self.shoulder_inside_rad
        return ObjectiveTerms(
            self.total[index],
            self.data[index],
            self.model_to_data[index],  # type: ignore[index]
            self.shoulder_prior[index],
            self.elbow_prior[index],
            self.pose[index],  # type: ignore[index]
            None if rad is None else rad[index],  # type: ignore[index]
        )


def _irls_weight(r: torch.Tensor, kind: str, scale: float) -> torch.Tensor:
    """``ρ'(r) / (2 r)``: the weight with which ``ρ(r)`` enters a Gauss–Newton step (``ρ(r)/r²`` form)."""
    s2 = scale * scale
    if kind == "geman_mcclure":
        return s2 / (r * r + s2) ** 2
    if kind == "truncated":
        return torch.where(r.abs() < scale, torch.full_like(r, 1.0 / s2), torch.zeros_like(r))
    a = r.abs()
    return torch.where(a <= scale, torch.full_like(r, 0.5 / s2), 0.5 / (scale * a.clamp_min(1e-12)))


@dataclass(frozen=True)
class Linearisation:
    """The objective of ``B`` hypotheses linearised at a pose (:meth:`ArmObjective.linearise`).

    Attributes:
        grad: ``(B, 4)`` gradient of the whole objective in ``θ = (δ, β)``.
        hessian: ``(B, 4, 4)`` its Gauss–Newton Hessian.
        grad_rest: ``(B, 4)`` gradient without the shoulder prior (``grad`` when it is off).
        hessian_rest: ``(B, 4, 4)`` Gauss–Newton Hessian without the shoulder prior.
        prior_signed: ``(B,)`` the shoulder prior's signed residual ``u`` (its penalty is
            ``relu(u)²``, weight included), or ``None`` when the prior is off.
        prior_jacobian: ``(B, 4)`` ``∂u/∂θ`` (forward differences), or ``None``.
        terms: the objective's terms at the pose.
    """

    grad: torch.Tensor
    hessian: torch.Tensor
    grad_rest: torch.Tensor
    hessian_rest: torch.Tensor
    prior_signed: torch.Tensor | None
    prior_jacobian: torch.Tensor | None
    terms: ObjectiveTerms


class ArmObjective:
    """The fitting objective of one frame (stateless: ``forward(q, β) -> ObjectiveTerms``).

    Args:
        points_mm: ``(N, 3)`` arm points of the frame, world mm (:func:`select_arm_points`).
        body: the arm's sizes.
        T_world_thorax: ``(4, 4)`` the known torso pose.
        cfg: weights, kernel and prior switches.
        limits: a :class:`armtrack.limits.model.JointLimitModel` (needed when the shoulder prior is on).
        viewpoints_mm: ``(C, 3)`` camera centres, for the model → data term's visibility test.

    Raises:
        ValueError: a shoulder prior is asked for without a model.
    """

    def __init__(
        self,
        points_mm: torch.Tensor | np.ndarray,
        body: ArmBody,
        T_world_thorax: torch.Tensor | np.ndarray,
        cfg: FitConfig,
        limits: object | None = None,
        viewpoints_mm: torch.Tensor | np.ndarray | None = None,
    ) -> None:
        self.points = torch.as_tensor(np.asarray(points_mm, dtype=np.float64)).reshape(-1, 3)
        self.body = body
        self.T = torch.as_tensor(np.asarray(T_world_thorax, dtype=np.float64))
        self.cfg = cfg
        self.use_shoulder = cfg.prior in ("shoulder", "both") and cfg.shoulder_weight > 0
        self.use_elbow = cfg.prior in ("elbow", "both") and cfg.elbow_weight > 0
        if self.use_shoulder and limits is None:
            raise ValueError(
                f"prior={cfg.prior!r} needs a joint-limit model; pass limits=JointLimitModel.load(...) "
                "or set prior='none' / 'elbow'"
            )
        self.limits = limits
        self.shoulder_prior = ShoulderPrior(limits) if self.use_shoulder else None
        self.viewpoints = (
            None
            if viewpoints_mm is None
            else torch.as_tensor(np.asarray(viewpoints_mm, dtype=np.float64)).reshape(-1, 3)
        )
        self.use_m2d = cfg.model_to_data_weight > 0 and self.points.shape[0] > 0
        self._tree = None
        if self.use_m2d:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.points.numpy())
        n_ring = 8
        n_len = max(cfg.model_samples_per_segment // n_ring, 1)
        t = (torch.arange(n_len, dtype=torch.float64) + 0.5) / n_len
        phi = torch.arange(n_ring, dtype=torch.float64) * (2 * math.pi / n_ring)
        tt, pp = torch.meshgrid(t, phi, indexing="ij")
        ring = torch.stack(
            (tt.reshape(-1), torch.cos(pp).reshape(-1), torch.sin(pp).reshape(-1)), -1
        )
        self._local_n = torch.cat((torch.zeros_like(ring[:, :1]), ring[:, 1:]), -1)
        self._ring = ring
        lo, hi = math.radians(cfg.elbow_min_deg), math.radians(cfg.elbow_max_deg)
        self._elbow_range = (lo, hi)

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    # ---- pieces ---------------------------------------------------------------------------
    def pose(self, shoulder_q: torch.Tensor, elbow_rad: torch.Tensor) -> ArmPose:
        """The posed arm of hypotheses ``(B, 4)``, ``(B,)`` (quaternions normalised inside)."""
        return forward_kinematics(shoulder_q, elbow_rad, self.body, self.T)

    def surface_samples(self, pose: ArmPose) -> tuple[torch.Tensor, torch.Tensor]:
        """Samples ``(B, S, 3)`` on the two capsules' cylinders and their outward unit normals."""
        pts, nrm = [], []
        for a, R, L, r in (
            (
                pose.shoulder_mm,
                pose.R_world_upper,
                self.body.upper_arm.length_mm,
                self.body.upper_arm.radius_mm,
            ),
            (
                pose.elbow_mm,
                pose.R_world_fore,
                self.body.forearm.length_mm,
                self.body.forearm.radius_mm,
            ),
        ):
            local_p = torch.cat((self._ring[:, :1] * L, self._ring[:, 1:] * r), -1)
            nrm.append(self._local_n @ R.transpose(-1, -2))
            pts.append(a[..., None, :] + local_p @ R.transpose(-1, -2))
        return torch.cat(pts, -2), torch.cat(nrm, -2)

    def associate(self, pose: ArmPose) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest cloud point ``(B, S)`` int64 of each surface sample and its visibility ``(B, S)``."""
        with torch.no_grad():
            s, n = self.surface_samples(pose.detach())
            _, idx = self._tree.query(s.reshape(-1, 3).numpy())  # type: ignore[union-attr]
            idx_t = torch.as_tensor(idx, dtype=torch.int64).reshape(s.shape[:-1])
            if self.viewpoints is not None and self.viewpoints.shape[0]:
                to_cam = self.viewpoints[None, None] - s[..., None, :]
                cos = (n[..., None, :] * to_cam).sum(-1) / torch.linalg.vector_norm(to_cam, dim=-1)
                vis = (cos.amax(-1) > self.cfg.visible_cos).to(s.dtype)
            else:
                vis = torch.ones(s.shape[:-1], dtype=s.dtype)
        return idx_t, vis

    def residuals(
        self,
        shoulder_q: torch.Tensor,
        elbow_rad: torch.Tensor,
        association: tuple[torch.Tensor, torch.Tensor] | None = None,
        *,
        prior: bool = True,
        radius: bool = False,
    ) -> dict[str, torch.Tensor]:
        """The residuals ``(B, n)`` of every term: ``data`` (signed distances, mm), ``m2d`` (sample →
        associated point distances, mm), ``shoulder`` and ``elbow`` (square roots of the weighted
        penalties); absent terms are ``(B, 0)``. With the shoulder prior on, ``shoulder_signed``
        ``(B, 1)`` is its residual before the ``relu`` (negative inside the valid set), and with
        ``radius=True`` ``shoulder_inside_rad`` ``(B,)`` is the model's certified inside radius.
        ``prior=False`` leaves the shoulder prior out (``shoulder`` empty): for poses known to
        lie inside."""
        q = shoulder_q / torch.linalg.vector_norm(shoulder_q, dim=-1, keepdim=True)
        pose = self.pose(q, elbow_rad)
        B = q.shape[0]
        empty = q.new_zeros(B, 0)
        out = {"data": empty, "m2d": empty, "shoulder": empty, "elbow": empty}
        if self.n_points:
            out["data"] = surface_distance(self.points, pose, self.body, self.cfg.hand)
        if self.use_m2d:
            idx, _ = association if association is not None else self.associate(pose)
            s, _ = self.surface_samples(pose)
            diff = s - self.points[idx]
            out["m2d"] = torch.sqrt((diff * diff).sum(-1) + 1e-12)
        if self.shoulder_prior is not None and prior:
            if radius:
                u, out["shoulder_inside_rad"] = self.shoulder_prior.signed_residual_and_radius(q)
            else:
                u = self.shoulder_prior.signed_residual(q)
            u = math.sqrt(self.cfg.shoulder_weight) * u
            out["shoulder"] = torch.relu(u)[:, None]
            out["shoulder_signed"] = u[:, None]  # before the relu: where the penalty starts
        if self.use_elbow:
            lo, hi = self._elbow_range
            r = torch.relu(lo - elbow_rad) + torch.relu(elbow_rad - hi)
            out["elbow"] = (math.sqrt(self.cfg.elbow_weight) * r)[:, None]
        return out

    def _terms(
        self, res: dict[str, torch.Tensor], vis: torch.Tensor | None, pose: ArmPose
    ) -> ObjectiveTerms:
        cfg = self.cfg
        B = pose.shoulder_mm.shape[0]
        zero = pose.shoulder_mm.new_zeros(B)
        data = (
            robust_kernel(res["data"], cfg.robust, cfg.robust_scale_mm).mean(-1)
            if res["data"].shape[-1]
            else zero
        )
        m2d = zero
        if res["m2d"].shape[-1] and vis is not None:
            rho = robust_kernel(res["m2d"], cfg.robust, cfg.robust_scale_mm)
            m2d = (rho * vis).sum(-1) / vis.sum(-1).clamp_min(1.0)
        sh = (res["shoulder"] ** 2).sum(-1)
        el = (res["elbow"] ** 2).sum(-1)
        total = data + cfg.model_to_data_weight * m2d + sh + el
        return ObjectiveTerms(total, data, m2d, sh, el, pose, res.get("shoulder_inside_rad"))

    def forward(
        self,
        shoulder_q: torch.Tensor,
        elbow_rad: torch.Tensor,
        *,
        prior: bool = True,
        radius: bool = False,
    ) -> ObjectiveTerms:
        """Objective terms of hypotheses ``shoulder_q (B, 4)`` (w, x, y, z), ``elbow_rad (B,)``.

        The model → data term uses each surface sample's nearest cloud point at this pose.
        ``prior=False`` leaves the shoulder prior out (its term 0): only for poses certified
        inside the valid set (see :func:`fit_arm`), where that is its exact value.
        ``radius=True`` also returns the prior's certified inside radius (``terms.shoulder_inside_rad``).
        """
        q = torch.as_tensor(shoulder_q, dtype=torch.float64).reshape(-1, 4)
        b = torch.as_tensor(elbow_rad, dtype=torch.float64).reshape(-1).expand(q.shape[0])
        q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
        pose = self.pose(q, b)
        assoc = self.associate(pose) if self.use_m2d else None
        res = self.residuals(q, b, assoc, prior=prior, radius=radius)
        return self._terms(res, None if assoc is None else assoc[1], pose)

    __call__ = forward

    # ---- Gauss–Newton pieces ---------------------------------------------------------------
    def normal_equations(
        self, q0: torch.Tensor, b0: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, ObjectiveTerms]:
        """Gradient ``(B, 4)`` and Gauss–Newton Hessian ``(B, 4, 4)`` of the objective at ``(q0, b0)``
        (all terms), and the objective's terms there; see :meth:`linearise`."""
        lin = self.linearise(q0, b0)
        return lin.grad, lin.hessian, lin.terms

    def linearise(self, q0: torch.Tensor, b0: torch.Tensor, *, prior: bool = True) -> Linearisation:
        """The objective linearised at ``(q0, b0)``: a :class:`Linearisation`.

        Parameters are ``θ = (δ, β)``, ``q = q0 ⊗ (1, δ/2)`` normalised (a retraction; ``δ`` in
        radians in the upper-arm frame). Robust terms enter by iteratively reweighted least
        squares, so the gradient is that of the objective and the Hessian the Gauss–Newton one.
        The residuals' Jacobians are forward differences (step 1e-6 in float64), evaluated with the
        base point as one batched call of :meth:`residuals`. The shoulder prior enters apart, by
        its signed residual and that residual's Jacobian (:meth:`add_shoulder_prior`), for the
        piecewise step of :func:`fit_arm`; ``prior=False`` leaves it out (``grad`` and
        ``hessian`` are then those of the rest, exact where the poses are certified inside).
        """
        cfg = self.cfg
        pose0 = self.pose(q0, b0)
        assoc = self.associate(pose0) if self.use_m2d else None
        B = q0.shape[0]

        # Jacobians by forward differences, all five parameter sets of an element in one batch
        # (forward-mode AD would work too, but is many times slower on the CPU for these ops).
        h = _FD_STEP
        q_all = self._fd_quaternions(q0)
        b_all = b0.repeat_interleave(5)
        b_all[4::5] += h
        assoc5 = None
        if assoc is not None:
            assoc5 = tuple(a.repeat_interleave(5, dim=0) for a in assoc)
        res5 = self.residuals(q_all, b_all, assoc5, prior=False)  # type: ignore[arg-type]
        keys = ("data", "m2d", "elbow")
        sizes = [res5[k].shape[-1] for k in keys]
        r5 = torch.cat([res5[k] for k in keys], -1).reshape(B, 5, -1)
        r0 = r5[:, 0]
        J = (r5[:, 1:] - r5[:, :1]) / h  # (B, 4, K): the residuals' Jacobian, transposed
        res = dict(zip(keys, torch.split(r0, sizes, dim=-1), strict=True))
        res["shoulder"] = r0.new_zeros(B, 0)
        terms = self._terms(res, None if assoc is None else assoc[1], pose0)
        # per-residual coefficients c·ω with  cost = Σ c ρ(r),  ∇cost = Σ 2 c ω r J,  H ≈ Σ 2 c ω J Jᵀ
        n = max(self.n_points, 1)
        coef = [_irls_weight(res["data"], cfg.robust, cfg.robust_scale_mm) / n]
        if sizes[1]:
            vis = assoc[1]  # type: ignore[index]
            w = cfg.model_to_data_weight * vis / vis.sum(-1, keepdim=True).clamp_min(1.0)
            coef.append(w * _irls_weight(res["m2d"], cfg.robust, cfg.robust_scale_mm))
        if sizes[2]:
            coef.append(r0.new_ones(B, sizes[2]))
        cw = 2.0 * torch.cat(coef, -1)  # (B, K)
        grad = (J @ (cw * r0)[..., None])[..., 0]
        H = (J * cw[:, None, :]) @ J.transpose(-1, -2)
        lin = Linearisation(grad, H, grad, H, None, None, terms)
        if prior and self.shoulder_prior is not None:
            lin = self.add_shoulder_prior(lin, q0, q_all)
        return lin

    def _fd_quaternions(self, q0: torch.Tensor) -> torch.Tensor:
        """``(5B, 4)``: per element the base point and the three rotation steps of the forward
        differences (``θ = h e_j``), then the base point again (the elbow step ``β + h``)."""
        B = q0.shape[0]
        theta = q0.new_zeros(B, 5, 3)
        theta[:, 1:4, :] = _FD_STEP * torch.eye(3, dtype=q0.dtype)
        return _retract(q0[:, None].expand(B, 5, 4), theta).reshape(B * 5, 4)

    def add_shoulder_prior(
        self, lin: Linearisation, q0: torch.Tensor, q_all: torch.Tensor | None = None
    ) -> Linearisation:
        """``lin`` (a :meth:`linearise` without the prior) with the shoulder prior linearised at
        ``q0 (B, 4)``: its signed residual ``u``, ``J = ∂u/∂θ`` (forward differences; no elbow
        dependence), the certified inside radius, and ``grad``, ``hessian`` and ``terms`` of the
        whole objective (``relu(u)²`` adds ``2·relu(u)·J`` and, outside, ``2·J Jᵀ``)."""
        if self.shoulder_prior is None:
            return lin
        B = q0.shape[0]
        if q_all is None:
            q_all = self._fd_quaternions(q0)
        q4 = q_all.reshape(B, 5, 4)[:, :4].reshape(B * 4, 4)
        u4, rad4 = self.shoulder_prior.signed_residual_and_radius(q4)
        u4 = (math.sqrt(self.cfg.shoulder_weight) * u4).reshape(B, 4)
        u0 = u4[:, 0]
        Jp = torch.cat(((u4[:, 1:] - u4[:, :1]) / _FD_STEP, u4.new_zeros(B, 1)), -1)
        r_sh = torch.relu(u0)[:, None]
        sh = r_sh[:, 0] ** 2
        t = lin.terms
        terms = replace(
            t, total=t.total + sh, shoulder_prior=sh, shoulder_inside_rad=rad4.reshape(B, 4)[:, 0]
        )
        grad = lin.grad_rest + 2.0 * r_sh * Jp
        H = lin.hessian_rest + (2.0 * (r_sh > 0).to(Jp.dtype) * Jp)[:, :, None] * Jp[:, None, :]
        return Linearisation(grad, H, lin.grad_rest, lin.hessian_rest, u0, Jp, terms)


_FD_STEP = 1e-6


def _piecewise_step(
    A: torch.Tensor, g: torch.Tensor, J: torch.Tensor, u0: torch.Tensor
) -> torch.Tensor:
    """``argmin_Δ ½ΔᵀAΔ + gᵀΔ + relu(u0 + J·Δ)²`` for ``A (B, 4, 4)`` SPD, ``g, J (B, 4)``, ``u0 (B,)``.

    The damped model of the rest of the objective plus the shoulder prior's piecewise model
    (``A`` and ``g`` carry the factor 2 of the cost's Gauss–Newton form, as in :func:`fit_arm`).
    With ``p = A⁻¹g`` and ``z = A⁻¹J``: the free step ``−p`` when it keeps ``y = u0 − J·p <= 0``;
    else the step with ``(u0 + J·Δ)²`` in the model, ``−p − z · 2y / (1 + 2 J·z)`` (a rank-one
    update), whose predicted residual ``y / (1 + 2 J·z)`` is positive too — so it is the exact
    minimiser of the convex piecewise model. The plain Gauss–Newton step sees no prior from
    inside (``relu``'s Jacobian is 0 there) and overshoots into trial steps that get rejected.
    """
    sol = torch.linalg.solve(A, torch.stack((g, J), -1))
    p, z = sol[..., 0], sol[..., 1]
    y = u0 - (J * p).sum(-1)
    s = (J * z).sum(-1).clamp_min(0.0)
    return -p - z * (2.0 * torch.relu(y) / (1.0 + 2.0 * s))[:, None]


def _secant_update(
    J: torch.Tensor,
    u0: torch.Tensor,
    step: torch.Tensor,
    prior_try: torch.Tensor,
    rows: torch.Tensor,
) -> torch.Tensor:
    """The prior's Jacobian ``J (B, 4)`` corrected, on ``rows`` (bool ``(B,)``), by the secant of
    a rejected trial step ``step (B, 4)`` that left the valid set farther than it predicted.

    The prior's residual curves up steeply past the boundary, so ``u0 + J·Δ`` (``u0 (B,)``, the
    residual at the base) can promise a step that stays inside while the trial lands well
    outside (``prior_try (B,)`` = ``relu(u)²`` there). A Broyden rank-one update makes the linear
    model exact along the trial's rotation, ``J' = J + (u_try − u0 − J·Δ) Δ / |Δ|²`` (the elbow
    part stays 0), so the re-solved piecewise step stops where the secant meets the boundary
    rather than retrying the same overshoot with a little more damping. Rows whose trial landed
    inside (``u_try`` unknown below 0) or no farther out than predicted are left as they are.
    """
    u_try = torch.sqrt(prior_try)
    d = torch.cat((step[:, :3], torch.zeros_like(step[:, 3:])), -1)
    miss = u_try - (u0 + (J * d).sum(-1))
    upd = rows & (u_try > 0) & (miss > 0)
    if not bool(upd.any()):
        return J
    scale = torch.where(upd, miss / (d * d).sum(-1).clamp_min(1e-30), torch.zeros_like(miss))
    return J + scale[:, None] * d


def _retract(q0: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """``q0 ⊗ (1, δ/2)``, normalised: a rotation by about ``|δ|`` radians about ``δ`` (upper-arm frame)."""
    d = torch.cat((torch.ones_like(delta[..., :1]), 0.5 * delta), -1)
    q = quaternion_multiply(q0, d)
    return q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)


@dataclass(frozen=True)
class FitResult:
    """What :func:`fit_arm` returns for a batch of ``B`` hypotheses (theseus-style).

    Attributes:
        shoulder_q: ``(B, 4)`` float64 fitted shoulder quaternions (w, x, y, z), canonical sign.
        elbow_rad: ``(B,)`` fitted elbow flexions, radians.
        status: per element, one of :data:`STATUSES` (``converged``, ``max_iter``, ``diverged``).
        best_cost: ``(B,)`` lowest objective reached (that of the returned parameters).
        last_cost: ``(B,)`` objective of the last trial step.
        terms: the objective's terms at the returned parameters.
        iterations: ``(B,)`` int64 Levenberg–Marquardt iterations (Jacobians) per element.
        history: ``(iterations + 1, B)`` objective after each iteration (first row: the start).
        time_s: wall time of the fit, seconds.
        prior_evaluations: batched evaluations of the shoulder prior (linearisations and trial
            steps) that were computed...
        prior_skips: ...and those skipped because every element stayed within its certified
            inside radius (see :func:`fit_arm`).
    """

    shoulder_q: torch.Tensor
    elbow_rad: torch.Tensor
    status: tuple[str, ...]
    best_cost: torch.Tensor
    last_cost: torch.Tensor
    terms: ObjectiveTerms
    iterations: torch.Tensor
    history: torch.Tensor
    time_s: float
    prior_evaluations: int = 0
    prior_skips: int = 0

    def __getitem__(self, index: int) -> FitResult:
        """Element ``index`` of the batch, kept as a batch of one."""
        sl = slice(index, index + 1 if index != -1 else None)
        return FitResult(
            self.shoulder_q[sl],
            self.elbow_rad[sl],
            self.status[sl],
            self.best_cost[sl],
            self.last_cost[sl],
            self.terms[sl],
            self.iterations[sl],
            self.history[:, sl],
            self.time_s,
            self.prior_evaluations,
            self.prior_skips,
        )


def fit_arm(
    objective: ArmObjective,
    init_q: torch.Tensor,
    init_elbow_rad: torch.Tensor,
    *,
    callback: Callable[[int, torch.Tensor], None] | None = None,
    max_iter: int | None = None,
) -> FitResult:
    """Minimise ``objective`` from ``B`` starting poses by batched Levenberg–Marquardt.

    Each iteration linearises every term at the current pose (:meth:`ArmObjective.linearise`),
    solves ``(H + λ·diag(H)) Δ = −g`` per element (with the elbow range on, the step's flexion is
    clipped into the range: a projected step), and accepts the step where it lowers the true
    objective (λ shrinks), else rejects it (λ grows, the element stays). An element stops when an
    accepted step gains less than ``tolerance_cost`` (relative) or moves less than
    ``tolerance_step_rad``; the rest go on until ``max_iter``.

    The shoulder prior ``relu(u)²`` enters the step by its piecewise model ``relu(u₀ + J·Δ)²``
    rather than by the Gauss–Newton model of ``relu(u)``, which is blind to the prior from inside
    the valid set (a zero Jacobian): a step the data would take far outside is cut back to where
    the linearised prior balances it, instead of being tried, rejected and re-tried with more
    damping. Where the step stays inside, or the pose is outside and stays outside, it is the
    plain Levenberg–Marquardt step. The prior's residual curves up past the boundary, so a step
    cut back to the linearised boundary can still land well outside; such a rejected trial
    corrects ``J`` by its secant (:func:`_secant_update`) before the retry, which then stops near
    the real boundary (on the inverted-arm scene: 15 rejected trials instead of 26).

    Where the prior is certainly 0 it is not evaluated at all: at the start and with each
    linearisation of the prior the model also returns its certified inside radius
    (:meth:`armtrack.limits.model.JointLimitModel.inside_radius_rad`); an element keeps that budget less
    the rotations it has taken since (a step ``δ`` turns the shoulder by at most ``|δ|``), and
    while every element's step stays within its budget the iteration needs neither the prior's
    linearisation nor its value at the trial poses — both exactly 0, so the iterates are those of
    the full evaluation up to the piecewise model's cut, which cannot bind inside the ball.

    Args:
        objective: the frame's :class:`ArmObjective`.
        init_q: ``(B, 4)`` starting shoulder quaternions (w, x, y, z).
        init_elbow_rad: ``(B,)`` starting elbow flexions, radians.
        callback: called as ``callback(iteration, total (B,))`` after each iteration.
        max_iter: overrides ``cfg.max_iter``.

    Returns:
        A :class:`FitResult`. Elements whose objective is not finite, or whose data cost exceeds
        ``cfg.diverged_data_cost`` at the end, are ``diverged``.
    """
    cfg = objective.cfg
    t0 = time.perf_counter()
    q = torch.as_tensor(init_q, dtype=torch.float64).reshape(-1, 4)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    B = q.shape[0]
    b = torch.as_tensor(init_elbow_rad, dtype=torch.float64).reshape(-1).expand(B).clone()
    lam = torch.full((B,), cfg.lm_lambda, dtype=torch.float64)
    active = torch.ones(B, dtype=torch.bool)
    done = torch.zeros(B, dtype=torch.bool)
    iters = torch.zeros(B, dtype=torch.int64)
    start = objective(q, b, radius=True)
    cur = start.total.detach()
    last = cur.clone()
    history = [cur.clone()]
    use_prior = objective.shoulder_prior is not None
    # per element: the certified inside radius where the prior was last evaluated, less the
    # rotation since (radians; 0: the prior must be evaluated)
    budget = (
        start.shoulder_inside_rad.clone()
        if start.shoulder_inside_rad is not None
        else torch.zeros(B, dtype=torch.float64)
    )
    prior_evals = prior_skips = 0
    eye = torch.eye(4, dtype=torch.float64)

    def step_system(
        lin: Linearisation, bi: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """``(g, H_step, diag, J_prior)`` of the step (the prior apart when it is linearised)."""
        H = lin.hessian
        if lin.prior_signed is not None:
            g, Jp, H_step = lin.grad_rest, lin.prior_jacobian, lin.hessian_rest
        else:
            g, Jp, H_step = lin.grad, None, H
        if objective.use_elbow:  # active set: a flexion at its bound, pushed outwards, stays
            lo_b, hi_b = objective._elbow_range
            fixed = ((bi <= lo_b + 1e-9) & (lin.grad[:, 3] > 0)) | (
                (bi >= hi_b - 1e-9) & (lin.grad[:, 3] < 0)
            )
            if bool(fixed.any()):  # (copies: the linearisation's tensors stay as they were)
                H, H_step, g = H.clone(), H_step.clone(), g.clone()
                for M in (H, H_step):
                    M[fixed, 3, :] = 0.0
                    M[fixed, :, 3] = 0.0
                    M[fixed, 3, 3] = 1.0
                g[fixed, 3] = 0.0
                if Jp is not None:
                    Jp = Jp.clone()
                    Jp[fixed, 3] = 0.0
        diag = torch.diagonal(H, dim1=-2, dim2=-1)
        # Marquardt scaling with a floor: an unobservable direction (the twist of a straight
        # arm) gets damped like a weakly observed one instead of taking noise-sized jumps
        diag = torch.maximum(diag, cfg.lm_min_diag * diag.amax(-1, keepdim=True)).clamp_min(1e-12)
        return g, H_step, diag, Jp

    def solve_step(
        lin: Linearisation,
        g: torch.Tensor,
        H_step: torch.Tensor,
        diag: torch.Tensor,
        Jp: torch.Tensor | None,
        lam_i: torch.Tensor,
    ) -> torch.Tensor:
        A = H_step + (lam_i[:, None, None] * (diag[:, :, None] * eye + 1e-9 * eye))
        if Jp is not None:
            step = _piecewise_step(A, g, Jp, lin.prior_signed)  # type: ignore[arg-type]
        else:
            step = -torch.linalg.solve(A, g[..., None])[..., 0]
        return torch.where(torch.isfinite(step), step, torch.zeros_like(step))

    with torch.no_grad():
        for it in range(cfg.max_iter if max_iter is None else max_iter):
            if not bool(active.any()):
                break
            idx = torch.nonzero(active).flatten()
            qi, bi = q[idx], b[idx]
            certified = use_prior and bool((budget[idx] > 0).all())
            lin = objective.linearise(qi, bi, prior=use_prior and not certified)
            iters[idx] += 1
            g, H_step, diag, Jp = step_system(lin, bi)
            first = solve_step(lin, g, H_step, diag, Jp, lam[idx])
            if certified and not bool(
                (torch.linalg.vector_norm(first[:, :3], dim=-1) <= budget[idx]).all()
            ):
                # the free step leaves some element's certified ball: the prior after all
                certified = False
                lin = objective.add_shoulder_prior(lin, qi)
                g, H_step, diag, Jp = step_system(lin, bi)
                first = solve_step(lin, g, H_step, diag, Jp, lam[idx])
            if use_prior:
                if certified:
                    prior_skips += 1
                else:
                    prior_evals += 1
                    budget[idx] = lin.terms.shoulder_inside_rad  # type: ignore[assignment]
            # up to a few damping increases per iteration, for the elements that keep failing
            pending = torch.ones(idx.shape[0], dtype=torch.bool)
            for attempt in range(6):
                if not bool(pending.any()):
                    break
                step = first if attempt == 0 else solve_step(lin, g, H_step, diag, Jp, lam[idx])
                q_try = _retract(qi, step[:, :3])
                b_try = bi + step[:, 3]
                if objective.use_elbow:  # projected step: the elbow range is a box
                    b_try = b_try.clamp(*objective._elbow_range)
                skip = False
                if use_prior:  # |δ| bounds the rotation, radians
                    turn = torch.linalg.vector_norm(step[:, :3], dim=-1)
                    skip = bool((turn <= budget[idx]).all())
                trial = objective(q_try, b_try, prior=not skip)
                if use_prior:
                    prior_skips, prior_evals = prior_skips + skip, prior_evals + (not skip)
                c_try = trial.total.detach()
                last[idx] = torch.where(pending, c_try, last[idx])
                ok = pending & torch.isfinite(c_try) & (c_try < cur[idx])
                small = step.abs().amax(-1) < cfg.tolerance_step_rad
                acc = idx[ok]
                if acc.numel():
                    gain = (cur[acc] - c_try[ok]) / cur[acc].abs().clamp_min(1e-12)
                    q[acc] = q_try[ok]
                    b[acc] = b_try[ok]
                    cur[acc] = c_try[ok]
                    lam[acc] = (lam[acc] / 3.0).clamp_min(1e-9)
                    if use_prior:
                        # within the budget: what is left of it; else unknown until the next
                        # linearisation (which computes the radius there)
                        budget[acc] = (budget[acc] - turn[ok]) if skip else 0.0
                    stop = (gain < cfg.tolerance_cost) | small[ok]
                    done[acc[stop]] = True
                rej = pending & ~ok
                if Jp is not None and not skip and bool(rej.any()):
                    Jp = _secant_update(Jp, lin.prior_signed, step, trial.shoulder_prior, rej)
                lam[idx[rej]] = lam[idx[rej]] * 4.0
                tiny = rej & small
                done[idx[tiny]] = True  # cannot improve even with a vanishing step: a minimum
                pending = rej & ~small
            active = ~done
            history.append(cur.clone())
            if callback is not None:
                callback(it + 1, cur.clone())
        terms = objective(q, b, prior=not (use_prior and bool((budget > 0).all())))
    status = []
    for i in range(B):
        if not math.isfinite(float(cur[i])) or float(terms.data[i]) > cfg.diverged_data_cost:
            status.append("diverged")
        elif bool(done[i]):
            status.append("converged")
        else:
            status.append("max_iter")
    return FitResult(
        shoulder_q=canonical_quaternion(q),
        elbow_rad=b,
        status=tuple(status),
        best_cost=terms.total.detach(),
        last_cost=last,
        terms=terms,
        iterations=iters,
        history=torch.stack(history),
        time_s=time.perf_counter() - t0,
        prior_evaluations=prior_evals,
        prior_skips=prior_skips,
    )


def search_initial_pose(objective: ArmObjective) -> FitResult:
    """First-frame initialisation without a warm start (see :class:`FitConfig`'s ``search_*``).

    Every combination of the grid's elevations, planes, twists and flexions is scored by the
    objective (data and priors, as configured); the ``search_keep`` best are refined together by
    :func:`fit_arm`, and the result holds the refined hypotheses sorted by objective (element 0 is
    the winner). Without priors a pose and its half-turned twin score the same; the tie goes to
    whichever the grid lists first.
    """
    from armtrack.limits.synth.subject import compose_swing_twist

    cfg = objective.cfg
    el, pl, tw, fl = (
        torch.tensor(v, dtype=torch.float64)
        for v in (
            cfg.search_elevations_deg,
            cfg.search_planes_deg,
            cfg.search_twists_deg,
            cfg.search_flexions_deg,
        )
    )
    E, P, W, F = torch.meshgrid(el, pl, tw, fl, indexing="ij")
    q = compose_swing_twist(E.reshape(-1), P.reshape(-1), W.reshape(-1))
    b = torch.deg2rad(F.reshape(-1))
    with torch.no_grad():
        scores = torch.cat(
            [objective(q[i : i + 64], b[i : i + 64]).total for i in range(0, q.shape[0], 64)]
        )
    k = min(cfg.search_keep, q.shape[0])
    top = torch.argsort(scores, stable=True)[:k]
    res = fit_arm(objective, q[top], b[top], max_iter=cfg.search_max_iter)
    order = torch.argsort(res.best_cost, stable=True)
    sel = order.tolist()
    return FitResult(
        shoulder_q=res.shoulder_q[order],
        elbow_rad=res.elbow_rad[order],
        status=tuple(res.status[i] for i in sel),
        best_cost=res.best_cost[order],
        last_cost=res.last_cost[order],
        terms=res.terms[order],
        iterations=res.iterations[order],
        history=res.history[:, order],
        time_s=res.time_s,
        prior_evaluations=res.prior_evaluations,
        prior_skips=res.prior_skips,
    )
