"""Shoulder priors for the prior study (issue 13): one protocol, one function that fits each kind.

The tracker's per-frame fit uses a shoulder prior through one call, ``prior.penalty_residual(q,
check=False)`` on unit quaternions ``q (..., 4)`` (w, x, y, z) of the shoulder in the right-arm
convention (:mod:`armtrack.limits.frames`): ``(...)`` residuals whose square is the penalty,
about (radians outside the valid set)², 0 inside. :class:`ShoulderPrior` is that interface plus
``contains`` and ``project`` for reports; :func:`fit_shoulder_prior` fits any of
:data:`PRIOR_KINDS` on the same range-of-motion quaternions:

* ``none``   — no shoulder prior (``None``);
* ``box``    — :class:`armtrack.limits.baselines.EulerBox` (Z-X-Y Euler-angle box);
* ``cone``   — :class:`armtrack.limits.baselines.SwingTwistCone` (swing cone, twist interval);
* ``nn``     — :class:`armtrack.limits.baselines.NearestNeighbourField` (balls around samples);
* ``paper``  — the learned field, the seed paper's fit (:class:`LearnedShoulderPrior`);
* ``guided`` — the learned field, the guided fit (:class:`LearnedShoulderPrior`).

Only the shoulder rotation is a prior's business: the elbow-flexion and pronation ranges are not
part of it; they stay in the tracker's objective, identical for every kind (``none`` included).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import torch

from armtrack.errors import InputError
from armtrack.limits.baselines import EulerBox, NearestNeighbourField, SwingTwistCone
from armtrack.limits.model import JointLimitModel

__all__ = [
    "PRIOR_KINDS",
    "QUICK_FIT",
    "LearnedShoulderPrior",
    "ShoulderPrior",
    "fit_shoulder_prior",
]

#: The kinds :func:`fit_shoulder_prior` builds, in the study's order.
PRIOR_KINDS = ("none", "box", "cone", "nn", "paper", "guided")

#: Settings of a quick learned fit (seconds on a few thousand samples; the same code paths).
QUICK_FIT: dict[str, dict[str, Any]] = {
    "guided": {"steps": 120, "refine_rounds": 0},
    "paper": {"max_subdivisions": 8, "steps_per_round": 100, "final_steps": 150},
}


@runtime_checkable
class ShoulderPrior(Protocol):
    """What the tracker and the study need of a shoulder prior (quaternions (w, x, y, z))."""

    name: str
    """A short label for tables and files."""

    def penalty_residual(self, q: torch.Tensor, *, check: bool = True) -> torch.Tensor:
        """``(...)`` residuals of unit quaternions ``q (..., 4)``, ``>= 0``, 0 inside, about the
        angle outside in radians; differentiable (reverse and forward mode); ``check=False``
        trusts ``q`` (the fit's inner loop)."""
        ...

    def contains(self, q: torch.Tensor) -> torch.Tensor:
        """Bool ``(...)``: whether each of ``q (..., 4)`` is valid."""
        ...

    def project(self, q: torch.Tensor) -> torch.Tensor:
        """``(..., 4)``: a valid orientation near each of ``q``; valid ones unchanged."""
        ...


class LearnedShoulderPrior(JointLimitModel):
    """A :class:`~armtrack.limits.model.JointLimitModel` with a :attr:`name` (the protocol's
    label); everything else is the model's, so the tracker accepts it as one."""

    @property
    def name(self) -> str:
        """``"learned_paper"`` or ``"learned_guided"``."""
        return f"learned_{self.method}"


def fit_shoulder_prior(
    kind: str,
    quaternions: object,
    *,
    seed: int = 0,
    quick: bool = False,
    nn_radius_deg: float | None = None,
    low_pct: float = 0.5,
    high_pct: float = 99.5,
    config: Mapping[str, Any] | None = None,
) -> ShoulderPrior | None:
    """Fit a shoulder prior of ``kind`` on range-of-motion quaternions ``(n, 4)`` (w, x, y, z).

    Args:
        kind: one of :data:`PRIOR_KINDS`.
        quaternions: ``(n, 4)`` shoulder orientations, right-arm convention.
        seed: the learned fits' seed (``LimitsConfig.seed``); the baselines' fits are
            deterministic without one.
        quick: learned fits with :data:`QUICK_FIT` (for tests and smoke runs).
        nn_radius_deg: ``nn``'s ball radius in degrees (default: its k-neighbour rule).
        low_pct, high_pct: ``box`` and ``cone``'s percentiles of the data kept inside.
        config: more :class:`~armtrack.limits.model.LimitsConfig` settings of the learned fits
            (``paper`` / ``guided`` sections are merged over the quick ones); ``method`` and
            ``seed`` come from ``kind`` and ``seed``.

    Returns:
        The fitted prior, or ``None`` for ``"none"``.

    Raises:
        InputError: an unknown ``kind``, or ``config`` naming ``method`` or ``seed``.
        ValueError: quaternions the fit refuses (too few, not unit, not finite).

    Example:
        >>> from armtrack.limits.synth import SyntheticSubject
        >>> q = SyntheticSubject().sample_valid(500, torch.Generator().manual_seed(0))
        >>> cone = fit_shoulder_prior("cone", q)
        >>> isinstance(cone, ShoulderPrior), float(cone.penalty_residual(q).median())
        (True, 0.0)
    """
    if kind not in PRIOR_KINDS:
        raise InputError(f"kind: expected one of {', '.join(PRIOR_KINDS)}, got {kind!r}")
    if kind == "none":
        return None
    if kind == "box":
        return EulerBox.fit(quaternions, low_pct, high_pct)
    if kind == "cone":
        return SwingTwistCone.fit(quaternions, low_pct, high_pct)
    if kind == "nn":
        return NearestNeighbourField.fit(quaternions, nn_radius_deg)
    extra = dict(config or {})
    clash = sorted({"method", "seed"} & extra.keys())
    if clash:
        raise InputError(
            f"config: {', '.join(clash)} is set by fit_shoulder_prior's kind and seed; "
            "remove it from config"
        )
    cfg: dict[str, Any] = {"method": kind, "seed": seed}
    if quick:
        cfg[kind] = dict(QUICK_FIT[kind])
    for key, value in extra.items():
        if key in QUICK_FIT and isinstance(value, Mapping):
            cfg[key] = {**cfg.get(key, {}), **value}
        else:
            cfg[key] = value
    return LearnedShoulderPrior.fit(quaternions, cfg)
