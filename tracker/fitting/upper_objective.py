"""The upper-body fit's objective: its settings (:class:`UpperFitConfig`) and its residuals,
Jacobians and normal equations (``_Objective``), shared by :func:`~armtrack.tracker.fitting.upper_fit.fit_upper_body`
and :func:`~armtrack.tracker.fitting.upper_fit.evaluate_upper_body` (which document the
objective's terms).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.autograd.forward_ad as fwAD
from pydantic import Field
from pydantic.dataclasses import dataclass as pydantic_dataclass
from scipy.spatial import cKDTree

from armtrack.config import STRICT
from armtrack.limits.model import JointLimitModel
from armtrack.tracker.fitting.shoulder_prior import ShoulderPrior
from armtrack.tracker.fitting.surface import irls_weight, robust_kernel
from armtrack.tracker.fitting.upper_distance_kernel import nearest_part_distances
from armtrack.tracker.fitting.upper_kinematics import (
    N_DOF,
    UpperBodyParams,
    UpperBodyPose,
    forward_upper_body,
    frame_twists,
    unpack_params,
)
from armtrack.tracker.fitting.upper_pose_kernel import (
    fast_pose,
    fast_pose_applies,
    fast_rigid_rows,
    fast_twists,
)
from armtrack.tracker.fitting.upper_prior_terms import (
    prior_residuals,
    range_residual,
    shoulder_residual,
    shoulder_residual_and_radius,
)
from armtrack.tracker.fitting.upper_surface import (
    PART_FRAME,
    PartShapes,
    part_frames,
    surface_distance,
    surface_samples,
)

__all__ = ["TERM_NAMES", "UpperFitConfig", "prior_residuals"]

#: The objective's terms (:attr:`UpperFitResult.terms`), each weighted; their sum is the objective.
TERM_NAMES = ("data", "model_to_data", "shoulder", "elbow", "pronation")


@pydantic_dataclass(config=STRICT)
class UpperFitConfig:
    """How one frame's upper body is fitted (lengths in mm, angles in degrees)."""

    use_limits: bool = True
    """The three priors (shoulder joint-limit field, elbow range, pronation range) on; ``False``
    turns exactly these off (``--no-limits``): same optimiser, data, starts and iterations."""
    robust: Literal["geman_mcclure", "huber", "truncated"] = "geman_mcclure"
    """Robust kernel of both data terms (:func:`armtrack.tracker.fitting.surface.robust_kernel`)."""
    robust_scale_mm: float = Field(25.0, gt=0.0)
    """Scale σ of the robust kernel, mm."""
    data_weight: float = Field(1.0, ge=0.0)
    """Weight ``w_d`` of the data → model term (mean robust cost per cloud point)."""
    model_to_data_weight: float = Field(0.5, ge=0.0)
    """Weight ``w_m`` of the model → data term (mean robust cost per used surface sample; 0 off)."""
    model_samples_density: int = Field(4, ge=2)
    """``density`` of :func:`armtrack.tracker.fitting.upper_surface.surface_samples` for the
    model → data term (4: about 520 samples, 400 of them exposed)."""
    visible_cos: float = 0.2
    """With viewpoints given, a sample is used when the cosine between its normal and the
    direction to some camera exceeds this (no occlusion test)."""
    shoulder_prior: bool = True
    """With ``use_limits``, the shoulder prior's term on; ``False`` keeps only the elbow and
    pronation ranges (the prior study's ``none``: no shoulder model needed)."""
    shoulder_weight: float = Field(1.0, ge=0.0)
    """Weight ``w_s`` of the shoulder prior's ``penalty(q)`` per arm (≈ radians² outside its
    range; any :class:`armtrack.tracker.fitting.shoulder_prior.ShoulderPrior`)."""
    elbow_weight: float = Field(10.0, ge=0.0)
    """Weight ``w_e`` of the elbow-range penalty (radians² outside the range), per arm."""
    elbow_min_deg: float = 0.0
    """Smallest elbow flexion of the range (0: straight). The default range 0–150° is the normal
    elbow range of motion of the AAOS tables (Norkin & White, *Measurement of Joint Motion*)."""
    elbow_max_deg: float = 150.0
    """Largest elbow flexion of the range."""
    pronation_weight: float = Field(10.0, ge=0.0)
    """Weight ``w_p`` of the pronation-range penalty (radians² outside the range), per arm."""
    pronation_min_deg: float = -90.0
    """Largest supination (negative pronation, from thumb up). The normal ranges of the AAOS
    tables (Norkin & White) are about 80° of supination and 80° of pronation; ±90° leaves a
    margin for the hand model's pronation not being the forearm's exactly."""
    pronation_max_deg: float = 90.0
    """Largest pronation from thumb up (palm down at +90°)."""
    max_iter: int = Field(30, ge=1)
    """Levenberg–Marquardt iterations (each: one Jacobian, up to ``max_retries`` trial steps)."""
    max_retries: int = Field(6, ge=1)
    """Trial steps per iteration, the damping growing after each rejected one."""
    lm_lambda: float = Field(1e-3, gt=0.0)
    """Initial damping, relative to the Gauss–Newton Hessian's diagonal (Marquardt scaling)."""
    lm_min_diag: float = Field(1e-9, ge=0.0)
    """Floor of the damping's diagonal, as a fraction of its largest entry: an unobservable
    direction (the twist of a straight arm seen without its hand) is damped, not left free."""
    tolerance_cost: float = Field(1e-6, gt=0.0)
    """Converged when an accepted step lowers the objective by less than this fraction."""
    tolerance_step_rad: float = Field(1e-6, gt=0.0)
    """Converged when every angle of the step is below this (radians)..."""
    tolerance_step_mm: float = Field(1e-3, gt=0.0)
    """...and every translation of the step below this (mm)."""
    jacobian: Literal["auto", "rigid", "differences", "forward_ad"] = "auto"
    """How the residuals' Jacobians are computed. ``rigid`` (``auto``): every part moves rigidly
    with its frame (:func:`~armtrack.tracker.fitting.upper_surface.part_frames`), so a distance's
    derivative is its gradient in space (from the compiled distance kernel) dotted with the
    frame's velocity (in closed form, :func:`~armtrack.tracker.fitting.upper_kinematics.frame_twists`;
    the body posed by the compiled kinematics of
    :mod:`~armtrack.tracker.fitting.upper_pose_kernel` in float64 on the CPU); exact, one distance
    evaluation per Jacobian instead of 17 (docs/tracker_upper.md, "Jacobians"). The references it
    is tested against: ``differences`` (forward differences, the 17 parameter sets in one batched
    evaluation; float64) and ``forward_ad`` (16 tangents through the whole objective)."""

    def __post_init__(self) -> None:
        for name in ("elbow", "pronation"):
            lo, hi = getattr(self, f"{name}_min_deg"), getattr(self, f"{name}_max_deg")
            if not lo < hi:
                raise ValueError(
                    f"{name}_min_deg / {name}_max_deg: expected min < max, got {lo:g} and {hi:g}"
                )


def _sample_template(
    sizes: torch.Tensor, density: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The model → data samples in their frames' coordinates: points and normals ``(M, 3)``,
    part ids and frame ids ``(M,)``, for a size vector ``(S,)`` (no autograd); they do not
    depend on the pose, so they are made once per sizes (at the neutral pose) and kept."""
    key = (sizes.detach().cpu().numpy().tobytes(), density, str(sizes.dtype), str(sizes.device))
    hit = _TEMPLATES.get(key)
    if hit is None:
        with torch.no_grad():
            neutral = UpperBodyParams.neutral((1,), dtype=sizes.dtype, device=sizes.device)
            pose = forward_upper_body(neutral, sizes.detach())
            ss = surface_samples(pose, density, exposed=False)
            R, o = part_frames(pose)
            f = torch.tensor(PART_FRAME, device=ss.part.device)[ss.part]
            Rt = R[0, f].transpose(-1, -2)  # (M, 3, 3)
            local = (Rt @ (ss.points_mm[0] - o[0, f])[..., None])[..., 0]
            normal = (Rt @ ss.normals[0][..., None])[..., 0]
        hit = (local, normal, ss.part, f)
        if len(_TEMPLATES) >= 16:  # a few body sizes in use at a time (calibration, tracking)
            _TEMPLATES.pop(next(iter(_TEMPLATES)))
        _TEMPLATES[key] = hit
    return hit


_TEMPLATES: dict[tuple[object, ...], tuple[torch.Tensor, ...]] = {}


@dataclass(frozen=True)
class _Association:
    """Model → data pairs fixed at a linearisation point: per element the nearest cloud point
    ``(B, M)`` of each surface sample and the samples used ``(B, M)`` (0/1 in the dtype)."""

    nearest: torch.Tensor
    used: torch.Tensor

    def repeat(self, k: int) -> _Association:
        return _Association(self.nearest.repeat_interleave(k, 0), self.used.repeat_interleave(k, 0))


class _Objective:
    """The objective of one frame as residuals of packed parameters ``x (B, 16)`` about reference
    shoulder quaternions ``ref (B, 2, 4)``."""

    def __init__(
        self,
        points: torch.Tensor,
        sizes: torch.Tensor,
        limits: ShoulderPrior | None,
        cfg: UpperFitConfig,
        viewpoints: torch.Tensor | None,
    ) -> None:
        self.points, self.sizes, self.cfg, self.viewpoints = points, sizes, cfg, viewpoints
        self.limits = limits if cfg.use_limits and cfg.shoulder_prior else None
        # a learned field certifies a ball inside it around each pose it evaluates
        self.certifies = isinstance(self.limits, JointLimitModel)
        self._inside_rad: torch.Tensor | None = None  # (B, 2) at the last linearisation
        self.use_m2d = cfg.model_to_data_weight > 0 and points.shape[0] > 0
        self._tree: cKDTree | None = None
        self._template: tuple[torch.Tensor, ...] | None = None
        self._posed_samples: tuple[UpperBodyPose, tuple[torch.Tensor, ...]] | None = None

    def _samples(self, pose: UpperBodyPose) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The model → data samples at ``pose``: points and normals ``(B, M, 3)``, part ids
        ``(M,)``. Samples ride rigidly on their part's frame, so with the sizes fixed they are
        :func:`surface_samples` once, kept in frame coordinates and moved with the frames; with
        sizes that require grad (calibration) :func:`surface_samples` itself."""
        if self._posed_samples is not None and self._posed_samples[0] is pose:
            return self._posed_samples[1]  # the same pose again (pairs, then the Jacobian)
        out = self._samples_at(pose)
        self._posed_samples = (pose, out)
        return out

    def _samples_at(self, pose: UpperBodyPose) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        density = self.cfg.model_samples_density
        if self.sizes.requires_grad:
            ss = surface_samples(pose, density, exposed=False)
            return ss.points_mm, ss.normals, ss.part
        R, o = part_frames(pose)  # (B, 7, 3, 3), (B, 7, 3)
        if self._template is None:
            self._template = _sample_template(self.sizes, density)
        local, normal, part, f = self._template
        Rf = R[:, f]  # (B, M, 3, 3)
        return (
            o[:, f] + (Rf @ local[..., None])[..., 0],
            (Rf @ normal[..., None])[..., 0],
            part,
        )

    def posed(
        self, x: torch.Tensor, ref: torch.Tensor
    ) -> tuple[UpperBodyParams, UpperBodyPose, PartShapes | None]:
        """The parameters, the posed body and (from the compiled kinematics) its primitives at
        ``x``: :func:`fast_pose` where no derivative is wanted, else the differentiable
        ``forward_upper_body`` (primitives ``None``: computed where needed)."""
        if fast_pose_applies(x, self.sizes):
            return fast_pose(x, ref, self.sizes)
        params = unpack_params(x, ref)
        return params, forward_upper_body(params, self.sizes), None

    def _nearest(self, s: torch.Tensor) -> torch.Tensor:
        """Index ``(...)`` of the nearest cloud point of each sample ``s (..., 3)``: a KD-tree
        of the cloud on the CPU (built once per frame), a brute-force search on other devices."""
        if s.device.type != "cpu":
            return torch.cdist(s.reshape(-1, 3), self.points).argmin(-1).reshape(s.shape[:-1])
        if self._tree is None:
            self._tree = cKDTree(self.points.detach().numpy())
        _, idx = self._tree.query(s.detach().reshape(-1, 3).numpy())
        return torch.as_tensor(idx, dtype=torch.int64).reshape(s.shape[:-1])

    def associate(
        self,
        x: torch.Tensor,
        ref: torch.Tensor,
        pose: UpperBodyPose | None = None,
        shapes: PartShapes | None = None,
    ) -> _Association | None:
        """Nearest cloud points and used samples at ``x`` (no autograd; ``pose`` and
        ``shapes``: the body posed at ``x`` and its primitives, when the caller has them)."""
        if not self.use_m2d:
            return None
        with torch.no_grad():
            if pose is None:
                _, pose, shapes = self.posed(x, ref)
            s, n, part = self._samples(pose)
            # exposed: not inside another part by more than 1 mm (as surface_samples)
            used = nearest_part_distances(s, pose, part, shapes)[0] > -1.0
            if self.viewpoints is not None:
                to_cam = self.viewpoints[None, None] - s[..., None, :]
                cos = (n[..., None, :] * to_cam).sum(-1) / torch.linalg.vector_norm(to_cam, dim=-1)
                used = used & (cos.amax(-1) > self.cfg.visible_cos)
            # only the used samples' pairs count (the others weigh 0): query those alone
            nearest = torch.zeros(used.shape, dtype=torch.int64, device=s.device)
            if bool(used.any()):
                nearest[used] = self._nearest(s[used])
        return _Association(nearest, used.to(s.dtype))

    def residuals(
        self,
        x: torch.Tensor,
        ref: torch.Tensor,
        assoc: _Association | None,
        *,
        shoulder: bool = True,
    ) -> dict[str, torch.Tensor]:
        """Residuals ``(B, n)`` per term: ``data`` and ``model_to_data`` distances (mm), and the
        priors' square roots ``shoulder``, ``elbow``, ``pronation`` (weights included).
        ``shoulder=False``: the shoulder's are zeros, unevaluated (:meth:`certified_inside`)."""
        params, pose, shapes = self.posed(x, ref)
        B = x.shape[0]
        empty = x.new_zeros(B, 0)
        out = dict.fromkeys(TERM_NAMES, empty)
        if self.points.shape[0]:
            if self._plain(x):  # values only: the compiled kernel
                out["data"] = nearest_part_distances(self.points, pose, None, shapes)[0]
            else:  # differentiable (calibration, the forward-mode reference)
                out["data"] = surface_distance(self.points, pose)
        if assoc is not None:
            s = self._samples(pose)[0]
            diff = s - self.points[assoc.nearest]
            out["model_to_data"] = torch.sqrt((diff * diff).sum(-1) + 1e-12)
        out.update(prior_residuals(params, self.limits, self.cfg, shoulder=shoulder))
        return out

    def certified_inside(self, step: torch.Tensor, inside_rad: torch.Tensor | None) -> bool:
        """Whether every element's trial ``x + step`` keeps both shoulders inside the balls
        certified at the linearisation (``inside_rad (B, 2)``, radians; ``None``: no
        certificate): a shoulder increment ``δ`` turns the arm by ``|δ|``, so where it is
        within the radius the shoulder residual is exactly 0 and need not be evaluated."""
        if inside_rad is None:
            return False
        increments = step[:, 6:].reshape(-1, 2, 5)[..., :3]  # per arm (PARAM_NAMES order)
        return bool((torch.linalg.vector_norm(increments, dim=-1) <= inside_rad).all())

    def _plain(self, x: torch.Tensor) -> bool:
        """Whether residuals at ``x`` need no derivatives (no autograd, not a dual tensor)."""
        if torch.is_grad_enabled() and (x.requires_grad or self.sizes.requires_grad):
            return False
        return fwAD.unpack_dual(x).tangent is None

    def _linearised_priors(self, params: UpperBodyParams) -> dict[str, torch.Tensor]:
        """The priors' residuals at a linearisation point; a certifying field also leaves each
        arm's inside radius there in ``_inside_rad`` (the same pass), else ``None``."""
        self._inside_rad = None
        if not self.certifies:
            return prior_residuals(params, self.limits, self.cfg)
        assert isinstance(self.limits, JointLimitModel)
        out = prior_residuals(params, self.limits, self.cfg, shoulder=False)
        out["shoulder"], self._inside_rad = shoulder_residual_and_radius(
            params.shoulder_q, self.limits, self.cfg
        )
        return out

    def robust_coefficients(
        self, res: dict[str, torch.Tensor], assoc: _Association | None
    ) -> dict[str, torch.Tensor]:
        """Per residual ``c`` with the term ``= Σ c ρ(r)`` (squares: ``ρ(r) = r²``, ``c = 1``)."""
        cfg = self.cfg
        c = {k: torch.ones_like(v) for k, v in res.items()}
        c["data"] = torch.full_like(res["data"], cfg.data_weight / max(self.points.shape[0], 1))
        if assoc is not None:
            c["model_to_data"] = (
                cfg.model_to_data_weight
                * assoc.used
                / assoc.used.sum(-1, keepdim=True).clamp_min(1)
            )
        return c

    def terms(
        self, res: dict[str, torch.Tensor], assoc: _Association | None
    ) -> dict[str, torch.Tensor]:
        """The weighted terms ``(B,)`` from residuals."""
        cfg = self.cfg
        c = self.robust_coefficients(res, assoc)
        out = {}
        for k, r in res.items():
            if k in ("data", "model_to_data"):
                rho = robust_kernel(r, cfg.robust, cfg.robust_scale_mm)
            else:
                rho = r * r
            out[k] = (c[k] * rho).sum(-1)
        return out

    def evaluate(
        self, x: torch.Tensor, ref: torch.Tensor, assoc: _Association | None = None
    ) -> dict[str, torch.Tensor]:
        """The terms at ``x``; the model → data pairs are those of ``x`` unless ``assoc`` is given."""
        if assoc is None:
            assoc = self.associate(x, ref)
        return self.terms(self.residuals(x, ref, assoc), assoc)

    def jacobian(
        self,
        x: torch.Tensor,
        ref: torch.Tensor,
        assoc: _Association | None,
        method: str,
        posed: tuple[UpperBodyParams, UpperBodyPose, PartShapes | None] | None = None,
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Residuals at ``x`` (per term ``(B, n)``) and the stacked Jacobian ``(B, 16, K)``
        (``posed``: :meth:`posed` at ``x``, when the caller has it)."""
        if method == "rigid":
            return self._jacobian_rigid(x, ref, assoc, posed)
        B = x.shape[0]
        keys = TERM_NAMES
        assoc_k = None if assoc is None else assoc.repeat(N_DOF + (method == "differences"))
        ref_k = ref.repeat_interleave(N_DOF + (method == "differences"), 0)
        eye = torch.eye(N_DOF, dtype=x.dtype, device=x.device)
        if method == "differences":
            h = _FD_STEP
            xs = x[:, None, :] + torch.cat((torch.zeros_like(eye[:1]), h * eye))[None]
            res = self.residuals(xs.reshape(-1, N_DOF), ref_k, assoc_k)
            sizes = [res[k].shape[-1] for k in keys]
            r = torch.cat([res[k] for k in keys], -1).reshape(B, N_DOF + 1, -1)
            r0, J = r[:, 0], (r[:, 1:] - r[:, :1]) / h
        else:
            with fwAD.dual_level():
                xs = x[:, None, :].expand(B, N_DOF, N_DOF).reshape(-1, N_DOF)
                dual = fwAD.make_dual(xs.contiguous(), eye.repeat(B, 1))
                res = self.residuals(dual, ref_k, assoc_k)
                sizes = [res[k].shape[-1] for k in keys]
                parts = [fwAD.unpack_dual(res[k]) for k in keys]
                r = torch.cat([p.primal for p in parts], -1).reshape(B, N_DOF, -1)
                tangents = [
                    torch.zeros_like(p.primal) if p.tangent is None else p.tangent for p in parts
                ]
                J = torch.cat(tangents, -1).reshape(B, N_DOF, -1)
            r0 = r[:, 0]
        split = dict(zip(keys, torch.split(r0, sizes, dim=-1), strict=True))
        return split, J

    def _jacobian_rigid(
        self,
        x: torch.Tensor,
        ref: torch.Tensor,
        assoc: _Association | None,
        posed: tuple[UpperBodyParams, UpperBodyPose, PartShapes | None] | None = None,
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """:meth:`jacobian` by rigid part motion (``UpperFitConfig.jacobian``): a residual ``r``
        at a point ``p`` whose part rides on frame ``f`` changes as ``∂r/∂θ = g · (ω_f × (p −
        o_f) + ȯ_f) = (ω_f, ȯ_f) · ((p − o_f) × g, g)`` with ``g = ∂r/∂p``."""
        B, N = x.shape[0], self.points.shape[0]
        frame_of = torch.tensor(PART_FRAME, dtype=torch.int64, device=x.device)
        with torch.no_grad():
            params, pose, shapes = self.posed(x, ref) if posed is None else posed
            origin = part_frames(pose)[1]  # (B, 7, 3)
        fast = fast_pose_applies(x, self.sizes)
        if fast:
            twists = fast_twists(x, pose)  # (B, 16, 7, 6)
        else:
            delta = x.detach()[:, 6:].reshape(B, 2, 5)[..., :3]
            twists = frame_twists(params.detach(), pose, delta).to(x.dtype)
        res: dict[str, torch.Tensor] = dict.fromkeys(TERM_NAMES, x.new_zeros(B, 0))
        blocks = []

        def rigid_block(p: torch.Tensor, g: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
            """``(B, 16, n)`` from points ``p``, spatial gradients ``g`` ``(B, n, 3)`` and their
            frames ``frame (B, n)``: every frame's twist against every lever, then each point's
            own frame picked (cheaper than gathering a twist per point); compiled
            (:func:`fast_rigid_rows`) where the kinematics are."""
            if fast:
                return fast_rigid_rows(p, g, frame, origin, twists)
            p = p.expand(B, -1, 3)
            o = torch.gather(origin, 1, frame[..., None].expand(-1, -1, 3))
            lever = torch.cat((torch.linalg.cross(p - o, g, dim=-1), g), -1)  # (B, n, 6)
            every = twists.reshape(B, N_DOF * 7, 6) @ lever.transpose(-1, -2)  # (B, 16·7, n)
            every = every.reshape(B, N_DOF, 7, -1)
            return torch.gather(every, 2, frame[:, None, None, :].expand(-1, N_DOF, 1, -1))[:, :, 0]

        if N:
            d, part, g = nearest_part_distances(self.points, pose, None, shapes)
            res["data"] = d
            # the point is fixed, the surface moves: the distance changes by −g · v
            blocks.append(-rigid_block(self.points, g, frame_of[part]))
        if assoc is not None:
            s, _, part = self._samples(pose)
            diff = s - self.points[assoc.nearest]
            r = torch.sqrt((diff * diff).sum(-1) + 1e-12)
            res["model_to_data"] = r
            blocks.append(rigid_block(s, diff / r[..., None], frame_of[part].expand(B, -1)))
        pri = self._linearised_priors(params)
        if pri:
            blocks.append(self._prior_jacobian(x, ref, params, pri))
            res.update(pri)
        J = torch.cat(blocks, -1) if blocks else x.new_zeros(B, N_DOF, 0)
        return res, J

    def _prior_jacobian(
        self,
        x: torch.Tensor,
        ref: torch.Tensor,
        params: UpperBodyParams,
        pri: dict[str, torch.Tensor],
    ) -> torch.Tensor:
        """The priors' Jacobian ``(B, 16, 2·len(pri))`` (columns in ``pri``'s order, two arms
        each) by central differences of step :data:`_CD_STEP` in float64, taken only where a
        residual can change: a range's in its own angle (``∓√w`` outside, 0 inside, half at the
        edge: a smoothed kink), the shoulder's in that arm's 3 increment parameters, and only
        for an arm outside the field (its ``relu`` is flat inside)."""
        B, cfg = x.shape[0], self.cfg
        blocks = []
        if "shoulder" in pri:
            J = x.new_zeros(B, N_DOF, 2)
            out = pri["shoulder"] > 0.0  # (B, 2)
            if bool(out.any()):
                limits = self.limits
                assert limits is not None  # "shoulder" in pri
                x64 = x.detach().to(torch.float64)
                h = torch.zeros(6, N_DOF, dtype=torch.float64, device=x.device)
                h[torch.arange(6), torch.tensor(_SHOULDER_COLUMNS)] = _CD_STEP
                xs = torch.cat((x64[:, None] + h, x64[:, None] - h), 1).reshape(-1, N_DOF)
                ref64 = ref.detach().to(torch.float64).repeat_interleave(12, 0)
                v = shoulder_residual(unpack_params(xs, ref64).shoulder_q, limits, cfg)
                v = v.reshape(B, 2, 2, 3, 2)  # (B, ±, arm of the increment, axis, arm of r)
                d = (v[:, 0] - v[:, 1]) / (2.0 * _CD_STEP)
                arm = torch.arange(2, device=x.device)
                d = d[:, arm, :, arm].permute(1, 2, 0)  # (B, 3, 2): an arm's own increment
                cols = torch.tensor(_SHOULDER_COLUMNS, device=x.device).reshape(2, 3)
                J[:, cols[0], 0] = d[..., 0].to(x.dtype)
                J[:, cols[1], 1] = d[..., 1].to(x.dtype)
                J = J * out[:, None, :]
            blocks.append(J)
        for name, (lo, hi), w, col in (
            ("elbow", (cfg.elbow_min_deg, cfg.elbow_max_deg), cfg.elbow_weight, _ELBOW_COLUMNS),
            (
                "pronation",
                (cfg.pronation_min_deg, cfg.pronation_max_deg),
                cfg.pronation_weight,
                _PRONATION_COLUMNS,
            ),
        ):
            angle = getattr(params, f"{name}_rad").detach().to(torch.float64)
            lo_r, hi_r = math.radians(lo), math.radians(hi)
            slope = (
                math.sqrt(w)
                * (
                    range_residual(angle + _CD_STEP, lo_r, hi_r)
                    - range_residual(angle - _CD_STEP, lo_r, hi_r)
                )
                / (2.0 * _CD_STEP)
            ).to(x.dtype)
            J = x.new_zeros(B, N_DOF, 2)
            J[:, col[0], 0] = slope[:, 0]
            J[:, col[1], 1] = slope[:, 1]
            blocks.append(J)
        return torch.cat(blocks, -1)

    def normal_equations(
        self, x: torch.Tensor, ref: torch.Tensor, method: str
    ) -> tuple[torch.Tensor, torch.Tensor, _Association | None, torch.Tensor, torch.Tensor | None]:
        """Gradient ``(B, 16)`` and Gauss–Newton Hessian ``(B, 16, 16)`` at ``x`` (robust terms
        by reweighting: ``∇ = Σ 2 c ω r J``, ``H = Σ 2 c ω J Jᵀ`` with ``ω = ρ'(r) / 2r``), the
        model → data pairs found at ``x``, the objective ``(B,)`` at ``x`` with those pairs and
        the shoulders' certified inside radii ``(B, 2)`` at ``x`` (``None``: none; the rigid
        Jacobian with a learned field gives them)."""
        cfg = self.cfg
        self._inside_rad = None
        with torch.no_grad():
            posed = self.posed(x, ref)
        assoc = self.associate(x, ref, posed[1], posed[2])
        res, J = self.jacobian(x, ref, assoc, method, posed if method == "rigid" else None)
        c = self.robust_coefficients(res, assoc)
        w = []
        for k in TERM_NAMES:
            if k in ("data", "model_to_data"):
                w.append(c[k] * irls_weight(res[k], cfg.robust, cfg.robust_scale_mm))
            else:
                w.append(c[k])
        cw = 2.0 * torch.cat(w, -1)
        r0 = torch.cat([res[k] for k in TERM_NAMES], -1)
        grad = (J @ (cw * r0)[..., None])[..., 0]
        H = (J * cw[:, None, :]) @ J.transpose(-1, -2)
        cost = sum(self.terms(res, assoc).values())
        return grad, H, assoc, cost, self._inside_rad  # type: ignore[return-value]


#: Columns of the packed parameters (:data:`PARAM_NAMES`) of the right and left arm's shoulder
#: increment, elbow flexion and pronation.
_SHOULDER_COLUMNS = (6, 7, 8, 11, 12, 13)
_ELBOW_COLUMNS = (9, 14)
_PRONATION_COLUMNS = (10, 15)

#: Forward-difference step (radians and mm alike), float64.
_FD_STEP = 1e-6
#: Central-difference step of the rigid Jacobian's kinematics and priors (radians and mm), float64.
_CD_STEP = 1e-5
