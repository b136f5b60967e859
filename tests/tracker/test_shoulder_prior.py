"""Shoulder priors of the prior study: every kind builds on the same range-of-motion samples and
answers the tracker's one call; what the learned field sees that the Euler box cannot."""

from __future__ import annotations

import math

import pytest
import torch
import torch.autograd.forward_ad as fwAD

from armtrack.errors import InputError
from armtrack.limits.baselines import EulerBox
from armtrack.limits.model import JointLimitModel
from armtrack.limits.rotations import axis_angle_to_quaternion, quaternion_multiply
from armtrack.limits.synth import SubjectROM, SyntheticSubject
from armtrack.tracker.fitting.shoulder_prior import (
    PRIOR_KINDS,
    LearnedShoulderPrior,
    ShoulderPrior,
    fit_shoulder_prior,
)

F64 = torch.float64
KINDS = [k for k in PRIOR_KINDS if k != "none"]


def _rom(subject: SyntheticSubject, n: int = 2000, seed: int = 0) -> torch.Tensor:
    return subject.sample_valid(n, torch.Generator().manual_seed(seed))


@pytest.fixture(scope="module")
def rom() -> torch.Tensor:
    """2,000 valid orientations of the default synthetic subject (seeded)."""
    return _rom(SyntheticSubject())


@pytest.fixture(scope="module")
def priors(rom: torch.Tensor) -> dict[str, ShoulderPrior | None]:
    """Every kind fitted once on :func:`rom` (quick learned fits: seconds each)."""
    return {k: fit_shoulder_prior(k, rom, quick=True) for k in PRIOR_KINDS}


def _half_turned(q: torch.Tensor) -> torch.Tensor:
    """``q`` turned 180° about the upper arm, the shoulder frame's local x
    (:mod:`armtrack.limits.frames`; the tracker's ``upper_track._twisted`` turns the same way)."""
    rx = axis_angle_to_quaternion(torch.tensor([math.pi, 0.0, 0.0], dtype=q.dtype))
    return quaternion_multiply(q, rx.expand_as(q))


# ---------------------------------------------------------------------------------- building


def test_every_kind_builds_and_satisfies_the_protocol(priors: dict) -> None:
    assert set(priors) == set(PRIOR_KINDS)
    assert priors["none"] is None
    names = []
    for kind in KINDS:
        p = priors[kind]
        assert isinstance(p, ShoulderPrior), kind
        assert isinstance(p.name, str) and p.name
        names.append(p.name)
    assert len(set(names)) == len(names)
    assert isinstance(priors["paper"], LearnedShoulderPrior)
    assert isinstance(priors["guided"], JointLimitModel)  # what the tracker's fit accepts
    assert (priors["paper"].method, priors["guided"].method) == ("paper", "guided")


@pytest.mark.parametrize("kind", KINDS)
def test_penalty_residual_on_the_training_samples(
    priors: dict, rom: torch.Tensor, kind: str
) -> None:
    """Finite, ``>= 0``, zero on most training samples, in both dtypes; the fast path gives the
    checked path's values."""
    p = priors[kind]
    r = p.penalty_residual(rom, check=False)
    assert r.shape == rom.shape[:1] and r.dtype == F64
    assert bool(torch.isfinite(r).all()) and bool((r >= 0).all())
    assert float((r == 0).double().mean()) > 0.7, f"{kind}: zero on too few training samples"
    torch.testing.assert_close(p.penalty_residual(rom), r)
    r32 = p.penalty_residual(rom.float(), check=False)
    assert r32.dtype == torch.float32 and bool(torch.isfinite(r32).all())


@pytest.mark.parametrize("kind", KINDS)
def test_forward_mode_tangents_are_finite(priors: dict, rom: torch.Tensor, kind: str) -> None:
    """The tracker's Jacobian path: forward-mode autograd through ``penalty_residual`` in float32
    (unit quaternions, ``check=False``), inside and outside."""
    p = priors[kind]
    q = torch.cat([rom[:16], _half_turned(rom[:16])]).float()
    with fwAD.dual_level():
        out = fwAD.unpack_dual(
            p.penalty_residual(fwAD.make_dual(q, torch.ones_like(q)), check=False)
        )
    assert out.tangent is not None and bool(torch.isfinite(out.tangent).all())


def test_unknown_kind_names_the_kinds(rom: torch.Tensor) -> None:
    with pytest.raises(InputError, match="none, box, cone, nn, paper, guided"):
        fit_shoulder_prior("hinge", rom)
    with pytest.raises(InputError, match="method"):
        fit_shoulder_prior("guided", rom, config={"method": "paper"})


def test_options_reach_the_fits(rom: torch.Tensor) -> None:
    nn = fit_shoulder_prior("nn", rom, nn_radius_deg=7.5)
    assert nn.radius_deg == 7.5  # type: ignore[union-attr]
    wide = fit_shoulder_prior("box", rom, low_pct=0.0, high_pct=100.0)
    assert bool(wide.contains(rom).all())  # type: ignore[union-attr]
    assert fit_shoulder_prior("none", rom) is None


# ---------------------------------------------------------------------- what the issue asks


def test_guided_field_rejects_the_half_turned_branch(priors: dict, rom: torch.Tensor) -> None:
    """Valid orientations turned 180° about the humerus are all invalid for the subject (its
    twist half-width stays below 90°); the learned (guided) field rejects at least 90% of them,
    with a positive penalty wherever it does."""
    subject = SyntheticSubject()
    test = _rom(subject, 1000, seed=5)
    turned = _half_turned(test)
    assert not bool(subject.contains(turned).any())
    guided = priors["guided"]
    rejected = ~guided.contains(turned)
    assert float(rejected.double().mean()) >= 0.9
    r = guided.penalty_residual(turned)
    assert bool((r[rejected] > 0).all())
    assert float(guided.contains(test).double().mean()) > 0.85  # yet it accepts the valid poses


def test_euler_box_cannot_see_swing_dependent_twist() -> None:
    """What it proves: the Euler box is a product of three intervals, so it accepts every
    recombination of one accepted orientation's flexion and ab/adduction with another's axial
    rotation. On a subject whose valid twist moves with the swing (centre −45° at the side,
    +35° at 90° abduction, half-width 30°) about a third or more of those recombinations are
    outside the true set — a twist valid only at another swing — and the box still accepts all
    of them, while the learned (guided) field, fitted on the same samples, accepts few of them
    and most valid poses. It says nothing about tracking."""
    rom_params = SubjectROM(
        name="coupled-twist",
        elevation_max_abduction_deg=110.0,
        elevation_max_anterolateral_deg=110.0,
        elevation_max_flexion_deg=110.0,
        elevation_max_anteromedial_deg=90.0,
        elevation_max_posterolateral_deg=90.0,
        twist_centre_side_deg=-45.0,
        twist_centre_abducted_deg=35.0,
        twist_centre_overhead_deg=60.0,
        twist_centre_forward_deg=0.0,
        twist_half_side_deg=30.0,
        twist_half_abducted_deg=30.0,
        twist_half_overhead_deg=30.0,
        twist_half_forward_deg=0.0,
    )
    subject = SyntheticSubject(rom_params)
    q = _rom(subject)
    box = fit_shoulder_prior("box", q)
    guided = fit_shoulder_prior("guided", q, quick=True)
    test = _rom(subject, 3000, seed=7)
    test = test[box.contains(test)]
    ang = EulerBox.angles_deg(test)
    other = torch.randperm(len(test), generator=torch.Generator().manual_seed(8))
    mixed = EulerBox.from_angles_deg(torch.cat([ang[:, :2], ang[other, 2:]], -1))
    invalid = ~subject.contains(mixed)
    assert float(invalid.double().mean()) > 0.3
    box_accepts = float(box.contains(mixed[invalid]).double().mean())
    guided_accepts = float(guided.contains(mixed[invalid]).double().mean())
    assert box_accepts > 0.99, box_accepts
    assert guided_accepts < 0.3, guided_accepts
    assert float(guided.contains(test).double().mean()) > 0.85
    assert float((box.penalty_residual(mixed[invalid]) == 0).double().mean()) > 0.99
