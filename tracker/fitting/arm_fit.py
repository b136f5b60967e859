"""Fitting the articulated arm to one frame's point cloud, with the joint-limit field as a prior.

:func:`fit_arm` minimises an :class:`armtrack.tracker.fitting.objective.ArmObjective` (data terms,
shoulder prior, elbow range) from a batch of starting poses by Levenberg–Marquardt;
:func:`search_initial_pose` finds a first pose without a warm start. ``docs/tracker_fit.md``
explains the method: why the inverted-arm trap happens, how the priors enter the step, the
certified inside radius, the secant correction and the twist starts. The pieces live in
:mod:`~armtrack.tracker.fitting.fit_config`, :mod:`~armtrack.tracker.fitting.surface`,
:mod:`~armtrack.tracker.fitting.objective` and :mod:`~armtrack.tracker.fitting.prior`; their public
names are importable from here too.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from armtrack.limits.rotations import canonical_quaternion, compose_swing_twist
from armtrack.tracker.fitting.fit_config import PRIOR_MODES, FitConfig, Prior
from armtrack.tracker.fitting.objective import (
    ArmObjective,
    Linearisation,
    ObjectiveTerms,
    retract,
)
from armtrack.tracker.fitting.prior import ShoulderPrior, piecewise_step, secant_update
from armtrack.tracker.fitting.surface import (
    robust_kernel,
    select_arm_points,
    surface_distance,
    torso_distance,
)

__all__ = [
    "PRIOR_MODES",
    "STATUSES",
    "ArmObjective",
    "FitConfig",
    "FitResult",
    "ObjectiveTerms",
    "Prior",
    "ShoulderPrior",
    "fit_arm",
    "robust_kernel",
    "search_grid",
    "search_initial_pose",
    "select_arm_points",
    "surface_distance",
    "torso_distance",
]

#: Per-element statuses of :class:`FitResult` (``no_data`` is set by the tracker for empty clouds).
STATUSES = ("converged", "max_iter", "diverged", "no_data")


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
    corrects ``J`` by its secant (:func:`~armtrack.tracker.fitting.prior.secant_update`) before
    the retry, which then stops near the real boundary.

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
            lo_b, hi_b = objective.elbow_range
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
            step = piecewise_step(A, g, Jp, lin.prior_signed)  # type: ignore[arg-type]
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
                q_try = retract(qi, step[:, :3])
                b_try = bi + step[:, 3]
                if objective.use_elbow:  # projected step: the elbow range is a box
                    b_try = b_try.clamp(*objective.elbow_range)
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
                    Jp = secant_update(Jp, lin.prior_signed, step, trial.shoulder_prior, rej)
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


def search_grid(cfg: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """The search grid of a config with ``search_elevations_deg``, ``search_planes_deg``,
    ``search_twists_deg`` and ``search_flexions_deg``: every combination as shoulder quaternions
    ``(G, 4)`` (:func:`armtrack.limits.rotations.compose_swing_twist`) and flexions ``(G,)`` in
    radians, float64, elevations varying slowest."""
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
    return q, torch.deg2rad(F.reshape(-1))


def search_initial_pose(objective: ArmObjective) -> FitResult:
    """First-frame initialisation without a warm start (see :class:`FitConfig`'s ``search_*``).

    Every combination of the grid's elevations, planes, twists and flexions is scored by the
    objective (data and priors, as configured); the ``search_keep`` best are refined together by
    :func:`fit_arm`, and the result holds the refined hypotheses sorted by objective (element 0 is
    the winner). Without priors a pose and its half-turned twin score the same; the tie goes to
    whichever the grid lists first.
    """
    cfg = objective.cfg
    q, b = search_grid(cfg)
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
