"""Keyframed motions: the swing–twist convention, keyframes hit, unit and smooth interpolation."""

from __future__ import annotations

import itertools

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from armtrack.config import ConfigError, load_config
from armtrack.limits.frames import REST_ROTATION
from armtrack.limits.rotations import geodesic_angle, quaternion_to_matrix, random_quaternion
from armtrack.tracker.synthetic.motion import (
    Keyframe,
    MotionConfig,
    ease,
    quaternion_to_swing_twist,
    sample_motion,
    swing_twist_to_quaternion,
)


def _deg(x: float) -> torch.Tensor:
    return torch.tensor(x, dtype=torch.float64)


@pytest.mark.parametrize(
    ("plane", "direction"),
    [(0.0, (0.0, 0.0, 1.0)), (90.0, (1.0, 0.0, 0.0)), (-90.0, (-1.0, 0.0, 0.0))],
    ids=["abduction+Z", "flexion+X", "extension-X"],
)
def test_convention_swing_plane(plane: float, direction) -> None:
    """Elevation 90° in plane 0 points the humerus to +Z (sideways), in plane 90° to +X (forward)."""
    R = quaternion_to_matrix(swing_twist_to_quaternion(_deg(90.0), _deg(plane), _deg(0.0)))
    torch.testing.assert_close(
        R[:, 0], torch.tensor(direction, dtype=torch.float64), atol=1e-12, rtol=0
    )


@pytest.mark.parametrize("plane", [-120.0, 0.0, 45.0])
def test_convention_zero_elevation_is_rest(plane: float) -> None:
    R = quaternion_to_matrix(swing_twist_to_quaternion(_deg(0.0), _deg(plane), _deg(0.0)))
    torch.testing.assert_close(R, REST_ROTATION, atol=1e-12, rtol=0)


def test_convention_positive_twist_is_external_at_rest() -> None:
    """Hanging arm, forearm forward (+X): +90° twist about the humerus swings the forearm to +Z."""
    R = quaternion_to_matrix(swing_twist_to_quaternion(_deg(0.0), _deg(0.0), _deg(90.0)))
    forearm = R @ torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)  # β = 90°: (cos β, 0, −sin β)
    torch.testing.assert_close(
        forearm, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), atol=1e-12, rtol=0
    )


@given(elev=st.floats(1.0, 179.0), plane=st.floats(-179.0, 179.0), twist=st.floats(-179.0, 179.0))
def test_swing_twist_round_trip(elev: float, plane: float, twist: float) -> None:
    q = swing_twist_to_quaternion(_deg(elev), _deg(plane), _deg(twist))
    e, p, t = quaternion_to_swing_twist(q)
    assert (
        abs(float(e) - elev) < 1e-6
        and abs(float(p) - plane) < 1e-6
        and abs(float(t) - twist) < 1e-6
    )
    _, _, t2 = quaternion_to_swing_twist(-q)
    assert abs(float(t2) - twist) < 1e-6, "swing–twist must be the same for q and −q"


def _motion(easing: str = "smoothstep") -> MotionConfig:
    return MotionConfig(
        keyframes=[
            Keyframe(
                frame=0, elevation_deg=75.0, plane_deg=60.0, twist_deg=0.0, elbow_flexion_deg=100.0
            ),
            Keyframe(
                frame=20, elevation_deg=80.0, plane_deg=60.0, twist_deg=90.0, elbow_flexion_deg=5.0
            ),
            Keyframe(frame=33, quaternion=(0.2, 0.9, -0.3, 0.1), elbow_flexion_deg=-10.0),
            Keyframe(time_s=2.0, elevation_deg=30.0, plane_deg=-20.0, elbow_flexion_deg=100.0),
        ],
        easing=easing,
    )


@pytest.mark.parametrize("easing", ["linear", "smoothstep"])
def test_keyframes_are_hit_exactly(easing: str) -> None:
    m = _motion(easing)
    fps = 25.0
    s = sample_motion(m, range(60), fps=fps)
    for k in m.keyframes:
        f = int(k.frame_index(fps))
        err = float(geodesic_angle(s.shoulder_q[f], k.shoulder_quaternion()))
        assert err < 1e-7, f"keyframe at frame {f}: rotation off by {err:.3g} rad"
        assert abs(float(s.elbow_flexion_deg[f]) - k.elbow_flexion_deg) < 1e-9


def test_interpolation_stays_unit_and_continuous() -> None:
    s = sample_motion(_motion(), range(0, 60), fps=25.0)
    norm_err = (s.shoulder_q.norm(dim=-1) - 1).abs().max()
    assert float(norm_err) < 1e-12
    dots = (s.shoulder_q[1:] * s.shoulder_q[:-1]).sum(-1)
    assert bool((dots > 0).all()), "quaternion signs must be continuous along the sequence"


def test_smoothstep_is_smooth() -> None:
    """Per-frame steps stay below 1.5× the segment's mean step and change gradually (C¹)."""
    m = _motion()
    s = sample_motion(m, range(0, 51), fps=25.0)
    step = geodesic_angle(s.shoulder_q[1:], s.shoulder_q[:-1])
    keys = [int(k.frame_index(25.0)) for k in m.keyframes]
    for a, b in itertools.pairwise(keys):
        total = float(geodesic_angle(s.shoulder_q[a], s.shoulder_q[b]))
        seg = step[a:b]
        assert float(seg.max()) <= 1.5 * total / (b - a) + 1e-9
        assert float(seg[0]) < 0.35 * total / (b - a) and float(seg[-1]) < 0.35 * total / (b - a)
        jerk = (seg[1:] - seg[:-1]).abs().max()
        assert float(jerk) < 6.0 * total / (b - a) ** 2 + 1e-9, (
            f"segment {a}–{b}: step changes by {float(jerk):.3g}"
        )
    b = s.elbow_flexion_deg
    bound = max(
        6.0 * abs(float(b[k1] - b[k0])) / (k1 - k0) ** 2 for k0, k1 in itertools.pairwise(keys)
    )
    assert float(b.diff().diff().abs().max()) < bound + 1e-9


def test_hold_outside_keyframes() -> None:
    s = sample_motion(_motion(), [55, 70], fps=25.0)
    assert float(geodesic_angle(s.shoulder_q[0], s.shoulder_q[1])) < 1e-12
    assert float(s.elbow_flexion_deg[1]) == 100.0


def test_ease_endpoints() -> None:
    u = torch.tensor([0.0, 0.5, 1.0, 2.0], dtype=torch.float64)
    assert ease(u, "smoothstep").tolist() == [0.0, 0.5, 1.0, 1.0]
    assert ease(u, "linear").tolist() == [0.0, 0.5, 1.0, 1.0]


def test_double_cover_keyframes() -> None:
    """A quaternion keyframe given as −q interpolates exactly as q does."""
    q = random_quaternion(generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    base = dict(frame=0, elevation_deg=40.0, plane_deg=10.0)
    a = MotionConfig([Keyframe(**base), Keyframe(frame=10, quaternion=tuple(q.tolist()))])
    b = MotionConfig([Keyframe(**base), Keyframe(frame=10, quaternion=tuple((-q).tolist()))])
    sa, sb = sample_motion(a, range(11)), sample_motion(b, range(11))
    assert float(geodesic_angle(sa.shoulder_q, sb.shoulder_q).max()) < 1e-12


@pytest.mark.parametrize(
    ("key", "message"),
    [
        ({"frame": 0, "elevation_deg": 10.0}, "plane_deg"),
        (
            {"frame": 0, "quaternion": [1, 0, 0, 0], "elevation_deg": 10.0, "plane_deg": 0.0},
            "not both",
        ),
        ({"elevation_deg": 10.0, "plane_deg": 0.0}, "exactly one of 'frame' and 'time_s'"),
        ({"frame": 0, "quaternion": [0, 0, 0, 0]}, "not a rotation"),
        ({"frame": 0, "elevation_deg": 1.0, "plane_deg": 0.0, "elbow": 3}, "unknown key"),
    ],
)
def test_bad_keyframes(key: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_config(MotionConfig, {"keyframes": [key]})


def test_keyframes_must_increase() -> None:
    m = MotionConfig(
        [
            Keyframe(frame=5, elevation_deg=0.0, plane_deg=0.0),
            Keyframe(frame=5, elevation_deg=1.0, plane_deg=0.0),
        ]
    )
    with pytest.raises(ValueError, match=r"keyframes\[1\]"):
        sample_motion(m, range(3))
