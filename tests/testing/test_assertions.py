"""The kit's assertions (:mod:`armtrack.testing.assertions`): each passes on the truth itself and
fails on a constructed bad track with a message that names the arm, the frames, their values
and the definition; frames come from the poses, lost frames are left out, and a check with
nothing to score fails."""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest
import torch

from armtrack.limits.rotations import axis_angle_to_quaternion, quaternion_multiply
from armtrack.testing import (
    TwistTrap,
    as_track,
    assert_mpjpe_below,
    assert_no_backwards_elbows,
    assert_no_half_turns,
    assert_twist_within,
    twist_trap,
)
from armtrack.tracker.fitting.upper_kinematics import UpperBodyParams, forward_upper_body
from armtrack.tracker.fitting.upper_metrics import UpperBodyTrack
from armtrack.tracker.fitting.upper_track import UpperFramePose

DEF_HALF = "(twist error > 90° on frames whose true elbow flexion is >= 30°)"


@pytest.fixture(scope="module")
def trap() -> TwistTrap:
    """12 frames: straight 0–5, the elbow at 15°, 30°, …, 90° on frames 6–11; the frame at
    exactly 30° (7) falls just below the threshold in radians, so 8–11 are observable."""
    return twist_trap(elevation_deg=40, straight_twist_deg=120)


def inverted(trap: TwistTrap, frames: list[int], side: int = 0) -> UpperBodyParams:
    """The truth with ``side``'s upper arm turned 180° about itself, the elbow bent backwards
    and the forearm turned back on ``frames``: the same joints and hand (the trap's wrong
    answer)."""
    p = trap.params
    q, e, r = p.shoulder_q.clone(), p.elbow_rad.clone(), p.pronation_rad.clone()
    half = axis_angle_to_quaternion(torch.tensor([math.pi, 0.0, 0.0], dtype=torch.float64))
    q[frames, side] = quaternion_multiply(q[frames, side], half)
    e[frames, side] = -e[frames, side]
    r[frames, side] = r[frames, side] + math.pi
    return dataclasses.replace(p, shoulder_q=q, elbow_rad=e, pronation_rad=r)


def track_of(trap: TwistTrap, params: UpperBodyParams) -> UpperBodyTrack:
    return UpperBodyTrack.from_fit(params, forward_upper_body(params, trap.sizes))


def poses_of(
    trap: TwistTrap, params: UpperBodyParams, first: int = 0, lost: tuple[int, ...] = ()
) -> list[UpperFramePose]:
    """``UpperFramePose`` rows of ``params`` numbered from ``first`` (rows ``lost`` lost)."""
    pose = forward_upper_body(params, trap.sizes)
    out = []
    for k in range(params.batch_shape[0]):
        p = params[k]

        def tup(t: torch.Tensor) -> tuple[float, ...]:
            return tuple(float(x) for x in t.reshape(-1))

        out.append(
            UpperFramePose(
                frame=first + k,
                status="lost" if k in lost else "ok",
                init="warm",
                thorax_rotvec_rad=tup(p.thorax_rotvec),  # type: ignore[arg-type]
                thorax_translation_mm=tup(p.thorax_translation_mm),  # type: ignore[arg-type]
                shoulder_quaternion_wxyz=(tup(p.shoulder_q[0]), tup(p.shoulder_q[1])),
                elbow_flexion_deg=tup(torch.rad2deg(p.elbow_rad)),  # type: ignore[arg-type]
                pronation_deg=tup(torch.rad2deg(p.pronation_rad)),  # type: ignore[arg-type]
                joints_mm=tuple(tup(j) for j in pose.joints_mm[k]),  # type: ignore[arg-type]
                objective=0.0,
                terms={},
                unexplained=0.0,
                limit_field=(math.nan, math.nan),
                n_points=500,
                starts=1,
                iterations=1,
                fit_time_s=0.0,
            )
        )
    return out


def test_every_assertion_passes_on_the_truth(trap: TwistTrap) -> None:
    """The truth, as a track or as poses, against itself or the trap."""
    for est in (trap.truth, poses_of(trap, trap.params)):
        assert_no_half_turns(est, trap)
        assert_no_half_turns(est, trap.truth, side="right")
        assert_no_backwards_elbows(est)
        assert_twist_within(est, trap, 1e-6, quantile=1.0)
        assert_mpjpe_below(est, trap, 1e-6)


def test_poses_become_the_stages_track(trap: TwistTrap) -> None:
    """:func:`as_track` turns poses into the track the tracking stage scores, and keeps their
    frame numbers and statuses."""
    poses = poses_of(trap, trap.params, first=100, lost=(3,))
    track, frames, status = as_track(poses)
    assert frames == list(range(100, 112)) and status.count("lost") == 1
    for name in ("joints_mm", "T_world_thorax", "elbow_rad", "pronation_rad"):
        assert np.allclose(getattr(track, name), getattr(trap.truth, name), atol=1e-9), name
    with pytest.raises(TypeError, match="list of UpperFramePose"):
        as_track([1, 2])


def test_half_turns_fail_with_frames_and_twist_errors(trap: TwistTrap) -> None:
    """The right arm inverted on the bent frames 6–11: the four observable ones (8–11) are half
    turns of 180°, listed with the definition; the left arm and the joints are fine."""
    bad = track_of(trap, inverted(trap, list(trap.flex_frames)))
    with pytest.raises(AssertionError) as err:
        assert_no_half_turns(bad, trap)
    assert str(err.value) == (
        f"right arm: 4 half turn(s) on 4 observable frames {DEF_HALF}: "
        "frames 8 (180°), 9 (180°), 10 (180°), 11 (180°)"
    )
    assert_no_half_turns(bad, trap, side="left")
    assert_mpjpe_below(bad, trap, 1e-6)  # the wrong answer puts the joints where the truth does


def test_half_turns_name_the_poses_frames_and_leave_lost_ones_out(trap: TwistTrap) -> None:
    """Poses numbered from 40 with frame 49 (row 9) lost: the message names frames 48, 50, 51
    and says one lost frame was left out."""
    poses = poses_of(trap, inverted(trap, [8, 9, 10, 11]), first=40, lost=(9,))
    with pytest.raises(AssertionError) as err:
        assert_no_half_turns(poses, trap)
    assert str(err.value) == (
        f"right arm: 3 half turn(s) on 3 observable frames {DEF_HALF}: "
        "frames 48 (180°), 50 (180°), 51 (180°) (1 lost frame(s) left out)"
    )


def test_backwards_elbows_fail_with_frames_and_flexions(trap: TwistTrap) -> None:
    """Inverted on the bent frames, every fitted flexion below −10° is listed (15° to 90°
    negated), the left arm too when both are inverted; no truth is needed."""
    one = track_of(trap, inverted(trap, list(trap.flex_frames)))
    with pytest.raises(AssertionError) as err:
        assert_no_backwards_elbows(one)
    assert str(err.value) == (
        "right arm: 6 backwards elbow(s) on 12 frames (fitted flexion < -10°): frames "
        "6 (-15°), 7 (-30°), 8 (-45°), 9 (-60°), 10 (-75°), 11 (-90°)"
    )
    assert_no_backwards_elbows(one, side="left")
    both = inverted(trap, [2], side=1)
    with pytest.raises(AssertionError, match=r"^left arm: 1 backwards elbow\(s\) on 12 frames"):
        assert_no_backwards_elbows(track_of(trap, both))


def test_twist_within_fails_with_the_quantile_and_worst_frames(trap: TwistTrap) -> None:
    """Two of the four observable frames inverted: the median twist error is 90° (above 20°),
    the 25th percentile 0° (within); the worst frames come first."""
    bad = track_of(trap, inverted(trap, [9, 11]))
    with pytest.raises(AssertionError) as err:
        assert_twist_within(bad, trap, 20.0, side="right")
    msg = str(err.value)
    assert msg.startswith(
        "right arm: median twist error 90.0° > 20° on 4 observable frames (|twist error| on "
        "frames whose true elbow flexion is >= 30°): worst frames 9 (180°), 11 (180°), 8 (0°)"
    ), msg
    assert_twist_within(bad, trap, 1e-6, quantile=0.25)
    with pytest.raises(AssertionError, match=r"75th percentile twist error 180\.0°"):
        assert_twist_within(bad, trap, 20.0, quantile=0.75)
    with pytest.raises(ValueError, match=r"quantile: expected a number in \[0, 1\]"):
        assert_twist_within(bad, trap, 20.0, quantile=50)


def test_mpjpe_fails_with_the_mean_and_worst_frames(trap: TwistTrap) -> None:
    """Every joint of frames 3 and 7 moved by 30 mm: the mean is 5 mm over 12 frames."""
    j = trap.truth.joints_mm.copy()
    j[[3, 7]] += np.array([0.0, 30.0, 0.0])
    bad = dataclasses.replace(trap.truth, joints_mm=j)
    with pytest.raises(AssertionError) as err:
        assert_mpjpe_below(bad, trap, 4.0)
    assert str(err.value) == (
        "MPJPE 5.0 mm >= 4 mm on 12 frames (mean over frames of the mean distance over the six "
        "joints): worst frames 3 (30.0 mm), 7 (30.0 mm), 0 (0.0 mm), 1 (0.0 mm), 2 (0.0 mm), "
        "4 (0.0 mm), 5 (0.0 mm), 6 (0.0 mm), …"
    )
    assert_mpjpe_below(bad, trap, 5.1)


def test_nothing_to_score_fails_and_mismatches_are_refused(trap: TwistTrap) -> None:
    """A truth whose elbows never reach 30°, or every frame lost, is not a pass; a truth of
    another length and an unknown side are refused."""
    low = dataclasses.replace(trap.truth, elbow_rad=np.full((12, 2), math.radians(29.0)))
    with pytest.raises(AssertionError, match=r"^right arm: no observable frame to check"):
        assert_no_half_turns(trap.truth, low, side="right")
    lost = poses_of(trap, trap.params, lost=tuple(range(12)))
    with pytest.raises(AssertionError, match=r"no fitted frame.*\(12 lost frame\(s\) left out\)"):
        assert_no_backwards_elbows(lost)
    with pytest.raises(AssertionError, match=r"^MPJPE: no frame with joint positions"):
        assert_mpjpe_below(lost, trap, 10.0)
    with pytest.raises(ValueError, match=r"truth: expected 4 frames .*, got 12"):
        assert_no_half_turns(twist_trap(frames=4).truth, trap)
    with pytest.raises(ValueError, match=re.escape("side: expected one of ('right', 'left')")):
        assert_no_backwards_elbows(trap.truth, side="both")
