"""Fitting the upper body to one frame's point cloud: :func:`fit_upper_body`, configured by
:class:`UpperFitConfig`.

The unknowns are the 16 parameters of :mod:`armtrack.tracker.fitting.upper_kinematics` (thorax
pose, and per arm the shoulder as a local rotation-vector increment, the elbow flexion and the
pronation); the body sizes are given. One value per start hypothesis of a batch ``(B,)``::

    E = w_d · mean_i ρ(d(p_i))                 data → model: signed distance of each cloud point
                                               to the body's surface (upper_surface), mm
      + w_m · mean_j ρ(|s_j − p_nn(j)|)        model → data: exposed (and, with viewpoints,
                                               camera-facing) surface samples s_j and their
                                               nearest cloud points
      + w_s · Σ_arms model.penalty(q_arm)      shoulder prior, one right-shoulder model for both
                                               arms (the left quaternion is in the right-arm
                                               convention already), ≈ rad² outside
      + w_e · Σ_arms relu-range(β)²            elbow range, rad²
      + w_p · Σ_arms relu-range(π)²            pronation range, rad²

``ρ`` is :func:`armtrack.tracker.fitting.surface.robust_kernel`. ``use_limits=False`` drops exactly
the last three terms. The minimiser is Levenberg–Marquardt with the robust terms by iteratively
reweighted least squares (the gradient is the objective's, the Hessian Gauss–Newton), Jacobians
by rigid part motion (see :attr:`UpperFitConfig.jacobian`). :func:`prefer_equivalents` moves a
fitted arm to the exactly equivalent pose (the model's symmetries,
:func:`~armtrack.tracker.fitting.upper_kinematics.arm_equivalents`) the priors like best.
Nothing here reads ground truth.

Example:
    >>> from armtrack.tracker.fitting.upper_body import UpperBodySizes
    >>> from armtrack.tracker.fitting.upper_kinematics import UpperBodyParams, forward_upper_body
    >>> from armtrack.tracker.fitting.upper_surface import surface_samples
    >>> pose = forward_upper_body(UpperBodyParams.neutral(), UpperBodySizes())
    >>> ss = surface_samples(pose, 4)
    >>> pts = ss.points_mm[ss.exposed]  # the model's own visible surface
    >>> res = fit_upper_body(pts, UpperBodyParams.neutral(), UpperBodySizes(), None,
    ...                      UpperFitConfig(use_limits=False))
    >>> res.status, round(float(res.objective[0]), 3)
    (('converged',), 0.0)
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch

from armtrack.checks import as_float_tensor, check_last_dims
from armtrack.errors import InputError
from armtrack.limits.model import JointLimitModel
from armtrack.limits.rotations import canonical_quaternion
from armtrack.tracker.fitting.shoulder_prior import ShoulderPrior
from armtrack.tracker.fitting.upper_body import UpperBodySizes, as_size_tensor
from armtrack.tracker.fitting.upper_kinematics import (
    N_DOF,
    UpperBodyParams,
    UpperBodyPose,
    arm_equivalents,
    pack_params,
    unpack_params,
)
from armtrack.tracker.fitting.upper_objective import (
    TERM_NAMES,
    UpperFitConfig,
    _Objective,
    prior_residuals,
)

__all__ = [
    "STATUSES",
    "TERM_NAMES",
    "UpperFitConfig",
    "UpperFitResult",
    "evaluate_upper_body",
    "fit_upper_body",
    "prefer_equivalents",
]

#: Per-element statuses of :class:`UpperFitResult`.
STATUSES = ("converged", "max_iter", "diverged")


@dataclass(frozen=True)
class UpperFitResult:
    """What :func:`fit_upper_body` returns for ``B`` start hypotheses (``B = 1`` for one start).

    Attributes:
        params: the fitted parameters, batch ``(B,)`` (canonical shoulder quaternions).
        pose: the posed body at ``params``, batch ``(B,)``.
        objective: ``(B,)`` the objective at ``params`` (model → data pairs found there).
        terms: :data:`TERM_NAMES` → ``(B,)`` weighted terms (exact zeros for terms that are off).
        iterations: ``(B,)`` int64 iterations (Jacobians) per element.
        status: per element, one of :data:`STATUSES`.
        time_s: wall time of the fit, seconds.
    """

    params: UpperBodyParams
    pose: UpperBodyPose
    objective: torch.Tensor
    terms: dict[str, torch.Tensor]
    iterations: torch.Tensor
    status: tuple[str, ...]
    time_s: float

    @property
    def best(self) -> int:
        """Index of the element with the lowest objective."""
        return int(torch.argmin(self.objective))


def _check_limits(limits: object, cfg: UpperFitConfig) -> ShoulderPrior | None:
    """The shoulder prior the objective uses (``None`` when its term is off), checked."""
    if not (cfg.use_limits and cfg.shoulder_prior):
        return None
    if limits is None:
        raise InputError(
            "limits: use_limits=True needs a right-shoulder joint-limit model; pass "
            "limits=JointLimitModel.load(...), set shoulder_prior=False (elbow and pronation "
            "ranges only) or use_limits=False"
        )
    if not isinstance(limits, JointLimitModel):
        if callable(getattr(limits, "penalty_residual", None)):
            return limits  # type: ignore[return-value]  # a baseline prior (shoulder_prior.py)
        raise TypeError(
            f"limits: expected a JointLimitModel, a ShoulderPrior or None, got "
            f"{type(limits).__name__}"
        )
    if limits.joint != "shoulder":
        raise InputError(
            f"limits: expected a shoulder model, got a {limits.joint!r} model; fit one on shoulder "
            "trials (armtrack limits fit)"
        )
    if limits.side != "right":
        raise InputError(
            f"limits: expected a right-shoulder model (it serves both arms: the left arm's "
            f"rotation is mirrored into the right-arm convention), got side {limits.side!r}; "
            "pass the right model (armtrack limits fit --side right)"
        )
    return limits


def _start_params(
    start: UpperBodyParams | torch.Tensor, reference_q: torch.Tensor | None
) -> UpperBodyParams:
    """The start as parameters of batch ``(B,)``."""
    if isinstance(start, UpperBodyParams):
        p = start
        if len(p.batch_shape) > 1:
            raise ValueError(f"start: expected batch shape () or (B,), got {tuple(p.batch_shape)}")
        if len(p.batch_shape) == 0:
            p = UpperBodyParams(
                *(
                    t[None]
                    for t in (
                        p.thorax_rotvec,
                        p.thorax_translation_mm,
                        p.shoulder_q,
                        p.elbow_rad,
                        p.pronation_rad,
                    )
                )
            )
        return p[:]
    x = as_float_tensor(start, "start")
    check_last_dims(x, "start", (N_DOF,), "packed upper-body parameters (PARAM_NAMES)")
    if x.ndim > 2:
        raise ValueError(f"start: expected shape (16,) or (B, 16), got {tuple(x.shape)}")
    x = x.reshape(-1, N_DOF)
    if reference_q is None:
        reference_q = UpperBodyParams.neutral(dtype=x.dtype, device=x.device).shoulder_q
    ref = as_float_tensor(reference_q, "reference_q").to(x)
    check_last_dims(ref, "reference_q", (2, 4), "reference shoulder quaternions (w, x, y, z)")
    return unpack_params(x, ref.expand(x.shape[0], 2, 4))


def _wrap_rotvec(rv: torch.Tensor) -> torch.Tensor:
    """Rotation vectors with angles above π replaced by their equivalents below it."""
    n = torch.linalg.vector_norm(rv, dim=-1, keepdim=True)
    return torch.where(n > math.pi, rv * (1.0 - 2.0 * math.pi / n.clamp_min(1e-12)), rv)


def evaluate_upper_body(
    points_mm: torch.Tensor,
    params: UpperBodyParams,
    sizes: UpperBodySizes | torch.Tensor,
    limits: ShoulderPrior | JointLimitModel | None,
    cfg: UpperFitConfig | None = None,
    *,
    viewpoints_mm: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """The weighted terms (:data:`TERM_NAMES` → ``(B,)``) of :func:`fit_upper_body`'s objective
    at ``params`` of batch ``(B,)``, differentiable in the parameters and in ``sizes`` (a
    tensor ``(S,)`` that requires grad: the calibration of body sizes); the model → data pairs
    are the nearest cloud points of each surface sample at ``params``. Dtype and device are
    those of ``params``; ``points_mm`` ``(N, 3)`` world mm, finite.
    """
    cfg = UpperFitConfig() if cfg is None else cfg
    limits = _check_limits(limits, cfg)
    if len(params.batch_shape) != 1:
        raise ValueError(
            f"params: expected batch shape (B,), got {tuple(params.batch_shape)}; index a "
            "batch or add one (params[None] for a single pose)"
        )
    dtype, device = params.thorax_rotvec.dtype, params.thorax_rotvec.device
    pts = as_float_tensor(points_mm, "points_mm").to(dtype=dtype, device=device)
    if pts.ndim != 2 or pts.shape[-1] != 3:
        raise ValueError(
            f"points_mm: expected shape (N, 3) (world points, mm), got {tuple(pts.shape)}"
        )
    s = as_size_tensor(sizes, dtype=dtype, device=device)
    view = None
    if viewpoints_mm is not None:
        view = as_float_tensor(viewpoints_mm, "viewpoints_mm").to(dtype=dtype, device=device)
    obj = _Objective(pts, s, limits, cfg, view)
    ref = params.shoulder_q.detach()  # detached: the gradient flows through the increments
    x = pack_params(params, ref)
    return obj.evaluate(x, ref)


def prefer_equivalents(
    params: UpperBodyParams,
    limits: ShoulderPrior | JointLimitModel | None,
    cfg: UpperFitConfig,
) -> tuple[UpperBodyParams, torch.Tensor]:
    """Per arm, the exact equivalent (:func:`~armtrack.tracker.fitting.upper_kinematics.arm_equivalents`)
    that the priors like best: the data cannot choose between them, the priors can.

    An arm changes only where an equivalent's prior cost is lower by more than ``1e-9`` (plus
    ``1e-6`` relative); without priors (``use_limits=False``) nothing changes, so the baseline
    without limits is untouched. ``params`` of batch ``(B,)``.

    Returns:
        The parameters ``(B,)`` and which arms changed, bool ``(B, 2)``.
    """
    if len(params.batch_shape) != 1:
        raise ValueError(f"params: expected batch shape (B,), got {tuple(params.batch_shape)}")
    B = params.batch_shape[0]
    if not cfg.use_limits:
        return params, torch.zeros(B, 2, dtype=torch.bool, device=params.elbow_rad.device)
    prior = _check_limits(limits, cfg)
    eq = arm_equivalents(params)  # (4, B)
    with torch.no_grad():
        flat = UpperBodyParams(
            *(
                t.reshape(4 * B, *t.shape[2:])
                for t in (
                    eq.thorax_rotvec,
                    eq.thorax_translation_mm,
                    eq.shoulder_q,
                    eq.elbow_rad,
                    eq.pronation_rad,
                )
            )
        )
        res = prior_residuals(flat, prior, cfg)
        cost = sum(r * r for r in res.values()).reshape(4, B, 2)  # type: ignore[union-attr]
    k = torch.argmin(cost, dim=0)  # (B, 2)
    best = cost.gather(0, k[None])[0]
    changed = best < cost[0] - (1e-9 + 1e-6 * cost[0])
    k = torch.where(changed, k, torch.zeros_like(k))
    pick = k[None, :, :, None]
    q = params.shoulder_q.expand(B, 2, 4)
    out = UpperBodyParams(
        params.thorax_rotvec.expand(B, 3),
        params.thorax_translation_mm.expand(B, 3),
        torch.where(changed[..., None], eq.shoulder_q.gather(0, pick.expand(1, B, 2, 4))[0], q),
        torch.where(changed, eq.elbow_rad.gather(0, k[None])[0], params.elbow_rad.expand(B, 2)),
        torch.where(
            changed, eq.pronation_rad.gather(0, k[None])[0], params.pronation_rad.expand(B, 2)
        ),
    )
    return out, changed


def fit_upper_body(
    points_mm: torch.Tensor,
    start: UpperBodyParams | torch.Tensor,
    sizes: UpperBodySizes | torch.Tensor,
    limits: ShoulderPrior | JointLimitModel | None,
    cfg: UpperFitConfig | None = None,
    *,
    reference_q: torch.Tensor | None = None,
    viewpoints_mm: torch.Tensor | None = None,
    free: torch.Tensor | None = None,
) -> UpperFitResult:
    """Fit the upper body to one frame's points from ``B`` starts by Levenberg–Marquardt.

    Each iteration linearises every term at the current parameters (the shoulders as increments
    about their current rotations), solves ``(H + λ·diag(H)) Δ = −g`` per element and accepts the
    step where it lowers the objective (λ shrinks), else retries with more damping; an element
    stops when an accepted step gains less than ``cfg.tolerance_cost`` (relative) or its step
    falls below the tolerances, or a step cannot be found. Dtype (float32/float64) and device
    are those of the start.

    Args:
        points_mm: ``(N, 3)`` the frame's cloud points, world mm (already selected: every point
            is explained by the body; outliers are tempered by the robust kernel).
        start: :class:`UpperBodyParams` of batch ``()`` or ``(B,)``, or packed vectors ``(16,)``
            / ``(B, 16)`` (:data:`armtrack.tracker.fitting.upper_kinematics.PARAM_NAMES`) about
            ``reference_q`` (default: the neutral hanging arms).
        sizes: the body sizes (not fitted here).
        limits: the right-shoulder prior serving both arms: a joint-limit model or any
            :class:`~armtrack.tracker.fitting.shoulder_prior.ShoulderPrior` (the study's
            baselines); ``None`` only with ``cfg.use_limits=False`` or ``cfg.shoulder_prior=False``.
        cfg: the fit's settings (default :class:`UpperFitConfig`).
        reference_q: ``(2, 4)`` or ``(B, 2, 4)`` the shoulders' reference of a packed start.
        viewpoints_mm: ``(C, 3)`` camera centres; with them the model → data term uses only the
            samples facing a camera.
        free: ``(16,)`` bool, the parameters that move (:data:`PARAM_NAMES` order); the others
            keep their start values (e.g. only the thorax while the arms are searched). Default
            all.

    Returns:
        :class:`UpperFitResult` of batch ``(B,)``.

    Raises:
        ValueError: points or starts of the wrong shape, or not finite.
        InputError: a limits model missing (with ``use_limits``), of another joint or side.
        TypeError: non-floating inputs, or ``limits`` not a model.
    """
    cfg = UpperFitConfig() if cfg is None else cfg
    t0 = time.perf_counter()
    limits = _check_limits(limits, cfg)
    p0 = _start_params(start, reference_q)
    dtype, device = p0.thorax_rotvec.dtype, p0.thorax_rotvec.device
    pts = as_float_tensor(points_mm, "points_mm")
    if pts.ndim != 2 or pts.shape[-1] != 3:
        raise ValueError(
            f"points_mm: expected shape (N, 3) (world points, mm), got {tuple(pts.shape)}"
        )
    pts = pts.to(dtype=dtype, device=device)
    if not bool(torch.isfinite(pts).all()):
        bad = int((~torch.isfinite(pts).all(-1)).sum())
        raise ValueError(
            f"points_mm: {bad} of {pts.shape[0]} points are NaN/inf; drop them first "
            "(points[torch.isfinite(points).all(-1)])"
        )
    x0 = pack_params(p0, p0.shoulder_q)
    if not bool(torch.isfinite(x0).all()):
        raise ValueError("start: expected finite parameters, got NaN/inf")
    s = as_size_tensor(sizes, dtype=dtype, device=device)
    view = None
    if viewpoints_mm is not None:
        view = as_float_tensor(viewpoints_mm, "viewpoints_mm").to(dtype=dtype, device=device)
        if view.ndim != 2 or view.shape[-1] != 3:
            raise ValueError(
                f"viewpoints_mm: expected shape (C, 3) (camera centres, mm), got {tuple(view.shape)}"
            )
    obj = _Objective(pts, s, limits, cfg, view)
    keep = None
    if free is not None:
        free_t = torch.as_tensor(free, dtype=torch.bool, device=device)
        if tuple(free_t.shape) != (N_DOF,):
            raise ValueError(f"free: expected shape ({N_DOF},) bools, got {tuple(free_t.shape)}")
        if not bool(free_t.all()):
            keep = free_t
    method = "rigid" if cfg.jacobian == "auto" else cfg.jacobian

    B = x0.shape[0]
    rv, tr = p0.thorax_rotvec.clone(), p0.thorax_translation_mm.clone()
    q = p0.shoulder_q / torch.linalg.vector_norm(p0.shoulder_q, dim=-1, keepdim=True)
    el, pr = p0.elbow_rad.clone(), p0.pronation_rad.clone()

    def packed() -> torch.Tensor:
        return torch.cat(
            (
                rv,
                tr,
                torch.cat((torch.zeros_like(q[..., 1:]), el[..., None], pr[..., None]), -1).reshape(
                    B, 10
                ),
            ),
            -1,
        )

    lam = torch.full((B,), cfg.lm_lambda, dtype=dtype, device=device)
    done = torch.zeros(B, dtype=torch.bool, device=device)
    iters = torch.zeros(B, dtype=torch.int64, device=device)
    eye = torch.eye(N_DOF, dtype=dtype, device=device)
    is_rad = torch.ones(N_DOF, dtype=torch.bool, device=device)
    is_rad[3:6] = False
    tol = torch.where(is_rad, cfg.tolerance_step_rad, cfg.tolerance_step_mm).to(dtype)
    with torch.no_grad():
        finite = torch.ones(B, dtype=torch.bool, device=device)  # objective finite so far
        for _ in range(cfg.max_iter):
            active = ~done & finite
            if not bool(active.any()):
                break
            idx = torch.nonzero(active).flatten()
            xi, qi = packed()[idx], q[idx]
            iters[idx] += 1
            # trial steps are judged with this iteration's model → data pairs and visible
            # samples held (c_ref too): re-pairing at each trial makes the objective jump
            # (samples crossing the visibility threshold) by more than a small step gains
            g, H, assoc, c_ref, inside_rad = obj.normal_equations(xi, qi, method)
            finite[idx] = torch.isfinite(c_ref)
            if keep is not None:  # fixed parameters: zero gradient, identity rows and columns
                g = g * keep
                H = H * (keep[:, None] & keep[None, :]) + torch.diag((~keep).to(dtype))
            diag = torch.diagonal(H, dim1=-2, dim2=-1)
            diag = torch.maximum(diag, cfg.lm_min_diag * diag.amax(-1, keepdim=True))
            diag = diag.clamp_min(torch.finfo(dtype).tiny)
            pending = torch.ones(idx.shape[0], dtype=torch.bool, device=device)
            for _ in range(cfg.max_retries):
                A = H + lam[idx, None, None] * (diag[..., None] * eye)
                step = -torch.linalg.solve(A, g[..., None])[..., 0]
                step = torch.where(torch.isfinite(step), step, torch.zeros_like(step))
                x_try = xi + step
                # a step that keeps both shoulders in their certified balls: the shoulder
                # residuals are exactly 0 there, unevaluated
                sure = obj.certified_inside(step, inside_rad)
                res_try = obj.residuals(x_try, qi, assoc, shoulder=not sure)
                c_try = sum(obj.terms(res_try, assoc).values())
                ok = pending & torch.isfinite(c_try) & (c_try < c_ref)
                small = (step.abs() < tol).all(-1)
                acc = idx[ok]
                if acc.numel():
                    p_try = unpack_params(x_try[ok], qi[ok])
                    gain = (c_ref[ok] - c_try[ok]) / c_ref[ok].abs().clamp_min(1e-30)
                    rv[acc] = _wrap_rotvec(p_try.thorax_rotvec)
                    tr[acc] = p_try.thorax_translation_mm
                    q[acc] = p_try.shoulder_q
                    el[acc], pr[acc] = p_try.elbow_rad, p_try.pronation_rad
                    lam[acc] = (lam[acc] / 3.0).clamp_min(1e-12)
                    done[acc[(gain < cfg.tolerance_cost) | small[ok]]] = True
                rej = pending & ~ok
                lam[idx[rej]] *= 4.0
                done[idx[rej & small]] = True  # no descent even for a vanishing step: a minimum
                pending = rej & ~small
                if not bool(pending.any()):
                    break
        params = UpperBodyParams(rv, tr, canonical_quaternion(q), el, pr)
        x_end = packed()
        _, pose, shapes = obj.posed(x_end, q)  # the compiled kinematics where they apply
        terms = obj.evaluate(x_end, q, obj.associate(x_end, q, pose, shapes))
    total = sum(terms.values())
    status = tuple(
        "diverged"
        if not math.isfinite(float(total[i]))
        else ("converged" if bool(done[i]) else "max_iter")
        for i in range(B)
    )
    return UpperFitResult(
        params=params,
        pose=pose,
        objective=total,
        terms=terms,
        iterations=iters,
        status=status,
        time_s=time.perf_counter() - t0,
    )
