"""The upper-body model's exact symmetries and how the priors choose among them.

Per arm the model's surface is unchanged by turning the hand slab over (``π + 180°``) and by the
"mirror" (upper arm half-turned about its axis, elbow bent the other way, hand turned over):
:func:`arm_equivalents` lists them, :func:`prefer_equivalents` picks the one the priors like
best, and the tracker uses it where a prior-bound refinement could not cross to it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from armtrack.limits.rotations import quaternion_multiply
from armtrack.tracker.fitting import upper_track
from armtrack.tracker.fitting.upper_body import UpperBodySizes
from armtrack.tracker.fitting.upper_fit import UpperFitConfig, prefer_equivalents
from armtrack.tracker.fitting.upper_kinematics import (
    ARM_SYMMETRIES,
    UpperBodyParams,
    arm_equivalents,
    forward_upper_body,
)
from armtrack.tracker.fitting.upper_surface import surface_distance
from armtrack.tracker.fitting.upper_track import UpperBodyTracker, UpperTrackConfig

from .test_upper_track import CAMERAS, IJ, RAISED, model_cloud, pose_params

F64 = torch.float64
SIZES = UpperBodySizes()
RANGES_ONLY = UpperFitConfig(shoulder_prior=False)


def random_params(seed: int, n: int = 4, dtype: torch.dtype = F64) -> UpperBodyParams:
    """``n`` random poses: any shoulder rotation, flexions and pronations in ±180°."""
    g = torch.Generator().manual_seed(seed)
    q = torch.nn.functional.normalize(torch.randn(n, 2, 4, generator=g, dtype=dtype), dim=-1)
    ang = (torch.rand(n, 4, generator=g, dtype=dtype) * 2 - 1) * math.pi
    return UpperBodyParams(
        torch.randn(n, 3, generator=g, dtype=dtype),
        torch.randn(n, 3, generator=g, dtype=dtype) * 500,
        q,
        ang[:, :2],
        ang[:, 2:],
    )


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), f32=st.booleans())
def test_equivalents_pose_the_same_surface(seed: int, f32: bool) -> None:
    """Every equivalent gives the same signed distance to any point, the same joints, and the
    same hand frame (identity and mirror) or the hand turned over (hand, mirror_hand); each
    symmetry undone by itself; float32 and float64 alike."""
    dtype = torch.float32 if f32 else F64
    tol = 2e-2 if f32 else 1e-7
    p = random_params(seed, dtype=dtype)
    eq = arm_equivalents(p)
    assert eq.batch_shape == (4, 4) and eq.elbow_rad.dtype == dtype
    pts = torch.randn(200, 3, generator=torch.Generator().manual_seed(seed), dtype=dtype) * 400
    pose0 = forward_upper_body(p, SIZES)
    d0 = surface_distance(pts, pose0)
    flip = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=dtype))
    for k, name in enumerate(ARM_SYMMETRIES):
        pose = forward_upper_body(eq[k], SIZES)
        assert torch.allclose(surface_distance(pts, pose), d0, atol=tol), name
        assert torch.allclose(pose.joints_mm, pose0.joints_mm, atol=tol), name
        hand = pose0.R_world_hand if name in ("identity", "mirror") else pose0.R_world_hand @ flip
        assert torch.allclose(pose.R_world_hand, hand, atol=tol * 1e-2 + 1e-6), name
        assert bool((eq.pronation_rad[k].abs() <= math.pi + 1e-6).all())
        twice = arm_equivalents(eq[k])[k]
        q_same = (twice.shoulder_q * p.shoulder_q).sum(-1).abs()
        assert torch.allclose(q_same, torch.ones_like(q_same), atol=1e-5), name
        assert torch.allclose(twice.elbow_rad, p.elbow_rad, atol=1e-6)


def test_prefer_without_priors_changes_nothing() -> None:
    """With ``use_limits=False`` no arm moves and the parameters are the very same values
    (the baseline without limits is untouched)."""
    p = random_params(3)
    out, changed = prefer_equivalents(p, None, UpperFitConfig(use_limits=False))
    assert not bool(changed.any())
    for a, b in zip(
        (out.shoulder_q, out.elbow_rad, out.pronation_rad),
        (p.shoulder_q, p.elbow_rad, p.pronation_rad),
        strict=True,
    ):
        assert torch.equal(a, b)


def test_prefer_moves_arms_into_the_ranges() -> None:
    """A backwards elbow becomes the forward-bent mirror and a pronation past its range's edge
    the slab turned over; an arm already inside its ranges stays as it was (exactly)."""
    deg = torch.deg2rad
    p = UpperBodyParams.neutral((3,))
    p = dataclasses.replace(
        p,
        elbow_rad=deg(torch.tensor([[-40.0, 30.0], [60.0, 60.0], [-20.0, 100.0]], dtype=F64)),
        pronation_rad=deg(torch.tensor([[10.0, 20.0], [120.0, -30.0], [-150.0, 0.0]], dtype=F64)),
    )
    out, changed = prefer_equivalents(p, None, RANGES_ONLY)
    assert changed.tolist() == [[True, False], [True, False], [True, False]]
    got_b = torch.rad2deg(out.elbow_rad).round().tolist()
    got_p = torch.rad2deg(out.pronation_rad).round().tolist()
    assert got_b == [[40.0, 30.0], [60.0, 60.0], [20.0, 100.0]]
    # (−40°, 10°): mirror_hand, (40°, 10°); (60°, 120°): hand, (60°, −60°); (−20°, −150°):
    # mirror, (20°, 30°) — each the one equivalent without any prior cost
    assert got_p == [[10.0, 20.0], [-60.0, -30.0], [30.0, 0.0]]
    assert torch.equal(out.shoulder_q[:, 1], p.shoulder_q[:, 1])
    pose_a, pose_b = forward_upper_body(p, SIZES), forward_upper_body(out, SIZES)
    assert torch.allclose(pose_a.joints_mm, pose_b.joints_mm, atol=1e-9)


class _OnlyNear:
    """A shoulder prior that accepts rotations near ``q0`` (residual ``1 − |⟨q, q0⟩|``)."""

    def __init__(self, q0: torch.Tensor) -> None:
        self.q0 = q0

    def penalty_residual(self, q: torch.Tensor, *, check: bool = True) -> torch.Tensor:
        return 1.0 - (q * self.q0.to(q)).sum(-1).abs()


def test_prefer_lets_the_shoulder_prior_undo_a_half_turn() -> None:
    """A straight arm half-turned about itself (the seed paper's Figure 4 at a straight elbow:
    the data cannot tell) goes back to the rotation the shoulder prior accepts."""
    p = pose_params(0.0, IJ, *RAISED)
    good = p.shoulder_q[0].clone()
    half = torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=F64)
    q = p.shoulder_q.clone()
    q[0] = quaternion_multiply(good, half)
    bad = dataclasses.replace(p, shoulder_q=q, elbow_rad=torch.tensor([0.0, 1.0], dtype=F64))[None]
    out, changed = prefer_equivalents(bad, _OnlyNear(good), UpperFitConfig())
    assert changed[0].tolist() == [True, False]
    assert float((out.shoulder_q[0, 0] * good).sum().abs()) == pytest.approx(1.0, abs=1e-12)


def test_warm_frame_crosses_to_the_equivalent_inside_the_range(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The right hand turned 110° (past the 90° pronation range) and seen as a cloud: a warm fit
    from 85° is held at the range's edge (the slab half-way between the two explanations), and
    the tracker instead lands on −70°, the same surface inside the range, with no prior cost.
    Without the equivalents (patched out) the edge is where it stays."""
    arms = ((40.0, 30.0), (0.0, 60.0), (0.0, 20.0), (90.0, 60.0), (110.0, 0.0))
    truth = pose_params(0.0, IJ, *arms)
    pts = model_cloud(truth, n=1500, noise_mm=1.0)
    start = dataclasses.replace(
        truth, pronation_rad=torch.deg2rad(torch.tensor([85.0, 0.0], dtype=F64))
    )
    cfg = UpperTrackConfig(fit=RANGES_ONLY, max_points=1500, warm_max_iter=12)

    def warm(prefer: bool) -> UpperBodyParams:
        if not prefer:
            monkeypatch.setattr(
                upper_track, "prefer_equivalents", lambda p, lim, c: (p, torch.zeros(1, 2) > 0)
            )
        tracker = UpperBodyTracker(SIZES, cfg, None, viewpoints_mm=CAMERAS)
        tracker.last, tracker.need_search = start, False
        rec = tracker.step(0, pts)
        monkeypatch.undo()
        return rec.params

    got = math.degrees(float(warm(True).pronation_rad[0]))
    assert got == pytest.approx(-70.0, abs=8.0)
    stuck = math.degrees(float(warm(False).pronation_rad[0]))
    assert stuck > 85.0
    assert np.isfinite(got)
