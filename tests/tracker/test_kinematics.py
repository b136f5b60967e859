"""Forward kinematics: the frame convention shared with limits.frames, batching, gradients."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from armtrack.limits.frames import REST_ROTATION, frames_from_markers
from armtrack.limits.rotations import (
    geodesic_angle,
    matrix_to_quaternion,
    quaternion_to_matrix,
    random_quaternion,
)
from armtrack.tracker.fitting.body import ArmBody
from armtrack.tracker.fitting.kinematics import (
    JOINTS,
    PARENTS,
    ArmPose,
    elbow_rotation,
    forward_kinematics,
    forward_kinematics_matrix,
    joint_offsets_mm,
)

from .conftest import random_rigid

#: Thorax markers in thorax coordinates (X forward, Y up, Z right), mm.
THORAX_MARKERS_MM = {
    "IJ": (60.0, 0.0, 0.0),
    "C7": (-60.0, 0.0, 0.0),
    "PX": (70.0, -200.0, 0.0),
    "T8": (-70.0, -200.0, 0.0),
}


def _transform(T: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    return (T[..., :3, :3] @ p[..., None])[..., 0] + T[..., :3, 3]


@given(
    seed=st.integers(0, 2**31 - 1),
    lo=st.sampled_from([20.5, 60.0]),
    hi=st.sampled_from([100.0, 169.5]),
)
def test_convention_fk_matches_frames_from_markers(seed: int, lo: float, hi: float) -> None:
    """Markers on the model's joints give back, through limits, the rotation it was posed with."""
    body = ArmBody()
    g = torch.Generator().manual_seed(seed)
    n = 8
    q = random_quaternion(n, generator=g, dtype=torch.float64)
    flex_deg = lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)
    T = random_rigid(n, generator=g)
    pose = forward_kinematics(q, torch.deg2rad(flex_deg), body, T)
    markers = {"shoulder": pose.shoulder_mm, "elbow": pose.elbow_mm, "wrist": pose.wrist_mm}
    for name, p in THORAX_MARKERS_MM.items():
        markers[name] = _transform(T, torch.tensor(p, dtype=torch.float64).expand(n, 3))
    frames = frames_from_markers(markers, reference="isb")
    assert frames.reference == "isb"
    assert bool(frames.valid.all()), frames.reasons
    err = geodesic_angle(frames.quaternions, q)
    assert float(err.max()) < 1e-6, (
        f"worst rotation error {float(err.max()):.3g} rad at {int(err.argmax())}"
    )
    flex_err = (frames.elbow_flexion_deg - flex_deg).abs()
    assert float(flex_err.max()) < 1e-6, (
        f"worst flexion error {float(flex_err.max()):.3g}° at {int(flex_err.argmax())}"
    )


def test_convention_rest_pose(body) -> None:
    """REST_ROTATION with 90° flexion: arm hanging along −Y, forearm forward along +X."""
    pose = forward_kinematics_matrix(
        REST_ROTATION, torch.tensor(math.pi / 2, dtype=torch.float64), body
    )
    sh = torch.tensor(body.shoulder_offset_mm, dtype=torch.float64)
    torch.testing.assert_close(pose.shoulder_mm, sh)
    torch.testing.assert_close(
        pose.elbow_mm, sh + torch.tensor([0.0, -300.0, 0.0], dtype=torch.float64)
    )
    torch.testing.assert_close(
        pose.wrist_mm - pose.elbow_mm, torch.tensor([260.0, 0.0, 0.0], dtype=torch.float64)
    )
    torch.testing.assert_close(
        pose.R_world_upper[:, 1], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    )


def test_convention_forearm_direction_any_sign(body) -> None:
    """The forearm points along R·(cos β, 0, −sin β) for every β, negative flexion included."""
    R = quaternion_to_matrix(
        random_quaternion(7, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    )
    beta = torch.linspace(-math.pi, math.pi, 7, dtype=torch.float64)
    pose = forward_kinematics_matrix(R, beta, body)
    d = torch.stack((torch.cos(beta), torch.zeros_like(beta), -torch.sin(beta)), -1)
    expect = (R @ d[..., None])[..., 0] * body.forearm.length_mm
    torch.testing.assert_close(pose.wrist_mm - pose.elbow_mm, expect)
    torch.testing.assert_close(elbow_rotation(beta)[..., :, 0], d)


def test_inverted_arm_identity(body) -> None:
    """(R·Rx(π), −β) puts elbow and wrist where (R, β) does; only the hinge axis flips."""
    g = torch.Generator().manual_seed(2)
    R = quaternion_to_matrix(random_quaternion(16, generator=g, dtype=torch.float64))
    beta = (torch.rand(16, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    T = random_rigid(16, generator=g)
    Rx_pi = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    a = forward_kinematics_matrix(R, beta, body, T)
    b = forward_kinematics_matrix(R @ Rx_pi, -beta, body, T)
    torch.testing.assert_close(a.elbow_mm, b.elbow_mm)
    torch.testing.assert_close(a.wrist_mm, b.wrist_mm)
    torch.testing.assert_close(a.hand_mm, b.hand_mm)
    torch.testing.assert_close(a.R_world_upper[..., 1], -b.R_world_upper[..., 1])


def test_double_cover_same_pose(body) -> None:
    q = random_quaternion(5, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    a = forward_kinematics(q, torch.tensor(1.0, dtype=torch.float64), body)
    b = forward_kinematics(-q, torch.tensor(1.0, dtype=torch.float64), body)
    torch.testing.assert_close(a.wrist_mm, b.wrist_mm)
    torch.testing.assert_close(a.R_world_fore, b.R_world_fore)


def test_unnormalised_quaternion_is_normalised(body) -> None:
    q = random_quaternion(5, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    a = forward_kinematics(q, 0.5, body)
    b = forward_kinematics(3.7 * q, 0.5, body)
    torch.testing.assert_close(a.wrist_mm, b.wrist_mm)


@pytest.mark.parametrize("batch", [(), (3, 4, 5)], ids=["scalar", "3x4x5"])
def test_batch_shapes(body, dtype, batch) -> None:
    g = torch.Generator().manual_seed(5)
    q = random_quaternion(*batch, generator=g, dtype=dtype)
    beta = torch.rand(batch, generator=g, dtype=torch.float64).to(dtype)
    T = random_rigid(*batch, generator=g).to(dtype)
    pose = forward_kinematics(q, beta, body, T)
    for name in ("shoulder_mm", "elbow_mm", "wrist_mm", "hand_mm"):
        v = getattr(pose, name)
        assert v.shape == (*batch, 3) and v.dtype == dtype, (name, v.shape, v.dtype)
    for name in ("R_world_upper", "R_world_fore", "R_world_thorax"):
        assert getattr(pose, name).shape == (*batch, 3, 3), name
    assert pose.T_world_thorax.shape == (*batch, 4, 4)
    assert pose.joints_mm.shape == (*batch, len(JOINTS), 3)
    assert pose.batch_shape == batch
    if batch:
        one = pose[1, 2, 3]
        torch.testing.assert_close(one.wrist_mm, pose.wrist_mm[1, 2, 3])
        assert one.R_world_fore.shape == (3, 3)
        ref = forward_kinematics(q[1, 2, 3], beta[1, 2, 3], body, T[1, 2, 3])
        torch.testing.assert_close(ref.wrist_mm, one.wrist_mm)


def test_broadcasting(body) -> None:
    """A batch of shoulders, one elbow flexion and one thorax pose broadcast together."""
    q = random_quaternion(6, generator=torch.Generator().manual_seed(6))
    pose = forward_kinematics(q, torch.tensor(0.3), body, torch.eye(4))
    assert pose.wrist_mm.shape == (6, 3) and pose.T_world_thorax.shape == (6, 4, 4)
    with pytest.raises(ValueError, match="broadcast"):
        forward_kinematics(q, torch.zeros(5), body)


def test_bone_lengths_follow_parents(body) -> None:
    """Every joint sits at its offset's distance from its parent (the tree in PARENTS)."""
    q = random_quaternion(4, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    pose = forward_kinematics(
        q,
        torch.tensor([-2.0, 0.0, 1.0, 3.0], dtype=torch.float64),
        body,
        random_rigid(4, generator=torch.Generator().manual_seed(8)),
    )
    off = joint_offsets_mm(body, dtype=torch.float64)
    J = pose.joints_mm
    for j, p in enumerate(PARENTS):
        if p >= 0:
            d = torch.linalg.vector_norm(J[:, j] - J[:, p], dim=-1)
            torch.testing.assert_close(d, off[j].norm().expand(4))


def test_offsets_override_is_differentiable(body) -> None:
    off = joint_offsets_mm(body, dtype=torch.float64).requires_grad_(True)
    pose = forward_kinematics(
        torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64), 0.0, body, offsets_mm=off
    )
    pose.wrist_mm[0].backward()
    torch.testing.assert_close(off.grad[2], torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))


def test_gradcheck_float64(body) -> None:
    g = torch.Generator().manual_seed(9)
    q = random_quaternion(3, generator=g, dtype=torch.float64).requires_grad_(True)
    beta = torch.tensor([-0.7, 0.01, 2.5], dtype=torch.float64, requires_grad=True)
    T = random_rigid(3, generator=g).requires_grad_(True)

    def f(q: torch.Tensor, beta: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
        p = forward_kinematics(q, beta, body, T)
        return torch.cat([p.elbow_mm, p.wrist_mm, p.hand_mm, p.R_world_fore.flatten(-2)], -1)

    assert torch.autograd.gradcheck(f, (q, beta, T), eps=1e-6, atol=1e-5)


def test_straight_and_reversed_elbow(body) -> None:
    """β = 0 continues the upper arm; β = −90° points the forearm along +a3."""
    q = matrix_to_quaternion(REST_ROTATION)
    straight = forward_kinematics(q, 0.0, body)
    torch.testing.assert_close(
        straight.wrist_mm[1] - straight.shoulder_mm[1], torch.tensor(-560.0, dtype=torch.float64)
    )
    back = forward_kinematics(q, -math.pi / 2, body)
    torch.testing.assert_close(back.wrist_mm - back.elbow_mm, 260.0 * REST_ROTATION[:, 2])


def test_errors_name_the_argument(body) -> None:
    with pytest.raises(ValueError, match="shoulder_q"):
        forward_kinematics(torch.zeros(3), 0.0, body)
    with pytest.raises(TypeError, match="shoulder_q"):
        forward_kinematics(torch.ones(4, dtype=torch.int64), 0.0, body)
    with pytest.raises(ValueError, match="T_world_thorax"):
        forward_kinematics(torch.tensor([1.0, 0, 0, 0]), 0.0, body, torch.eye(3))


def test_pose_is_frozen(body) -> None:
    pose = forward_kinematics(torch.tensor([1.0, 0, 0, 0]), 0.0, body)
    assert isinstance(pose, ArmPose)
    with pytest.raises(AttributeError):
        pose.wrist_mm = torch.zeros(3)  # type: ignore[misc]
    assert not pose.detach().wrist_mm.requires_grad
