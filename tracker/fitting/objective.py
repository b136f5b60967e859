"""The fitting objective of one frame: :class:`ArmObjective`, its terms and its linearisation.

Per frame the unknowns are the shoulder rotation ``q`` (unit quaternion (w, x, y, z), the
upper-arm frame in the ISB thorax frame, as in :mod:`armtrack.limits.frames`) and the elbow flexion
``β`` (radians). The optimiser moves a rotation vector ``δ`` (radians, upper-arm frame) about a
reference ``q₀``: ``q = q₀ ⊗ exp(δ)`` (:func:`retract`), so ``δ_x`` twists the upper arm about
itself. One value per hypothesis of a batch::

    E = mean_i ρ(d(p_i))                          data → model: signed distance of each cloud point
                                                  to the arm surface, robust kernel ρ ∈ [0, 1]
      + w_m · mean_j ρ(min_i |s_j − p_i|)         model → data: samples s_j on the capsules' sides
                                                  facing a camera find a cloud point nearby
      + w_s · model.penalty(q)                    shoulder prior: 0 inside the joint-limit field,
                                                  ≈ (radians outside)² outside
      + w_e · (relu(β_min − β)² + relu(β − β_max)²)   elbow range, radians²

The long explanation (why the priors, how the solver uses them): ``docs/tracker_fit.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch

from armtrack.limits.rotations import quaternion_multiply
from armtrack.tracker.fitting.body import ArmBody
from armtrack.tracker.fitting.fit_config import FitConfig
from armtrack.tracker.fitting.kinematics import ArmPose, forward_kinematics
from armtrack.tracker.fitting.prior import ShoulderPrior
from armtrack.tracker.fitting.surface import irls_weight, robust_kernel, surface_distance

__all__ = ["ArmObjective", "Linearisation", "ObjectiveTerms", "retract"]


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
        points_mm: ``(N, 3)`` arm points of the frame, world mm (:func:`armtrack.tracker.fitting.surface.select_arm_points`).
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
        self.use_shoulder = cfg.prior.uses_shoulder and cfg.shoulder_weight > 0
        self.use_elbow = cfg.prior.uses_elbow and cfg.elbow_weight > 0
        if self.use_shoulder and limits is None:
            raise ValueError(
                f"prior='{cfg.prior}' needs a joint-limit model; pass limits=JointLimitModel.load(...) "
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
        self.elbow_range = (lo, hi)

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
            lo, hi = self.elbow_range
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
        inside the valid set (see :func:`armtrack.tracker.fitting.arm_fit.fit_arm`), where that is its exact value.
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
        piecewise step of :func:`armtrack.tracker.fitting.arm_fit.fit_arm`; ``prior=False`` leaves it out (``grad`` and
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
        coef = [irls_weight(res["data"], cfg.robust, cfg.robust_scale_mm) / n]
        if sizes[1]:
            vis = assoc[1]  # type: ignore[index]
            w = cfg.model_to_data_weight * vis / vis.sum(-1, keepdim=True).clamp_min(1.0)
            coef.append(w * irls_weight(res["m2d"], cfg.robust, cfg.robust_scale_mm))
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
        return retract(q0[:, None].expand(B, 5, 4), theta).reshape(B * 5, 4)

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


def retract(q0: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """``q0 ⊗ (1, δ/2)``, normalised: a rotation by about ``|δ|`` radians about ``δ`` (upper-arm frame)."""
    d = torch.cat((torch.ones_like(delta[..., :1]), 0.5 * delta), -1)
    q = quaternion_multiply(q0, d)
    return q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
