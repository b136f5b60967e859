"""The shoulder prior as the fit sees it, and the two pieces of the Levenberg–Marquardt step that
handle it: the exact step of its piecewise model and the secant correction after an overshoot.

:class:`ShoulderPrior` wraps ``model.penalty(q)`` of a joint-limit model (the penalty, its signed
residual and the model's certified inside radius, radians); :func:`piecewise_step` and
:func:`secant_update` are used by :func:`armtrack.tracker.fitting.arm_fit.fit_arm`. Why they are
needed: ``docs/tracker_fit.md``.
"""

from __future__ import annotations

import torch

__all__ = ["ShoulderPrior", "piecewise_step", "secant_update"]


class ShoulderPrior:
    """The shoulder prior ``model.penalty(q)`` of a :class:`armtrack.limits.model.JointLimitModel`.

    A thin adapter over the model's unchecked fast path (``check=False``: no input validation, no
    synchronisation), which is what the fit's inner loop needs; the fit passes unit quaternions
    ``(B, 4)`` float64 (w, x, y, z) only. :meth:`signed_residual` is the penalty's residual
    before its ``relu``, whose forward differences tell the Levenberg–Marquardt step where the
    penalty starts (see :func:`armtrack.tracker.fitting.arm_fit.fit_arm`).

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


def piecewise_step(
    A: torch.Tensor, g: torch.Tensor, J: torch.Tensor, u0: torch.Tensor
) -> torch.Tensor:
    """``argmin_Δ ½ΔᵀAΔ + gᵀΔ + relu(u0 + J·Δ)²`` for ``A (B, 4, 4)`` SPD, ``g, J (B, 4)``, ``u0 (B,)``.

    The damped model of the rest of the objective plus the shoulder prior's piecewise model
    (``A`` and ``g`` carry the factor 2 of the cost's Gauss–Newton form, as in ``fit_arm``).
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


def secant_update(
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
