"""``armtrack.limits.frames``: shoulder frames from markers, against markers synthesised from known rotations.

The synthetic arm follows the module docstring's convention: in the shoulder frame ``R`` (columns
``a1, a2, a3``, expressed in ISB thorax axes X forward, Y up, Z right) the upper arm is ``+x`` and
the forearm at elbow flexion ``β`` is ``(cos β, 0, −sin β)``. The thorax markers sit at
IJ = (60, 0, 0), C7 = (−60, 0, 0), PX = (70, −200, 0), T8 = (−70, −200, 0) (mm), whose ISB frame is
the identity; everything is then moved by a random rigid lab pose.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from armtrack.limits.frames import (
    REST_ROTATION,
    THORAX_MARKERS,
    ShoulderFrames,
    frames_from_markers,
    mirror_markers,
    thorax_frame,
)
from armtrack.limits.rotations import matrix_to_quaternion, quaternion_to_matrix, random_quaternion

F64 = torch.float64
THORAX = {
    "IJ": (60.0, 0.0, 0.0),
    "C7": (-60.0, 0.0, 0.0),
    "PX": (70.0, -200.0, 0.0),
    "T8": (-70.0, -200.0, 0.0),
}
SHOULDER = (-20.0, -30.0, 180.0)  # right shoulder: +Z is the subject's right
L1, L2 = 300.0, 250.0


def assert_close(actual: torch.Tensor, expected: torch.Tensor, atol: float, what: str) -> None:
    """Fail with the worst absolute difference and the index where it occurred."""
    actual, expected = torch.broadcast_tensors(actual.to(F64), expected.to(F64))
    diff = (actual - expected).abs()
    worst = float(diff.max()) if diff.numel() else 0.0
    if not worst <= atol:
        idx = tuple(int(i) for i in np.unravel_index(int(diff.argmax()), tuple(diff.shape)))
        raise AssertionError(
            f"{what}: worst |difference| {worst:.3g} > {atol:.3g} at index {idx}: "
            f"got {actual[idx].item():.12g}, expected {expected[idx].item():.12g}"
        )


def arm_markers(rot: torch.Tensor, beta: torch.Tensor) -> dict[str, torch.Tensor]:
    """Markers in thorax coordinates, ``(frames, 3)``, for shoulder rotations ``rot (frames, 3, 3)``
    and elbow flexions ``beta (frames,)`` in radians."""
    n = rot.shape[0]
    s = torch.tensor(SHOULDER, dtype=F64).expand(n, 3)
    elbow = s + L1 * rot[:, :, 0]
    fore = torch.stack((torch.cos(beta), torch.zeros_like(beta), -torch.sin(beta)), dim=-1)
    wrist = elbow + L2 * (rot @ fore.unsqueeze(-1)).squeeze(-1)
    out = {"shoulder": s.clone(), "elbow": elbow, "wrist": wrist}
    out.update({k: torch.tensor(v, dtype=F64).expand(n, 3).clone() for k, v in THORAX.items()})
    return out


def move(
    markers: dict[str, torch.Tensor], rot: torch.Tensor, shift: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Apply a rigid pose ``x ↦ rot x + shift`` (per frame: ``rot (frames, 3, 3)``, ``shift (frames, 3)``)."""
    return {k: (rot @ v.unsqueeze(-1)).squeeze(-1) + shift for k, v in markers.items()}


def random_pose(n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    rot = quaternion_to_matrix(random_quaternion(n, generator=g, dtype=F64))
    return rot, 1000.0 * torch.randn(n, 3, generator=g, dtype=F64)


@st.composite
def scenes(
    draw: st.DrawFn, n: int = 6
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(R thorax-coords, β radians, lab rotation, lab shift) for ``n`` frames."""
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    betas = draw(st.lists(st.floats(20.5, 169.5), min_size=n, max_size=n))
    rot = quaternion_to_matrix(random_quaternion(n, generator=g, dtype=F64))
    lab_rot, lab_shift = random_pose(n, g)
    return rot, torch.deg2rad(torch.tensor(betas, dtype=F64)), lab_rot, lab_shift


# ---------------------------------------------------------------- the convention, pinned


def test_convention_rest_pose() -> None:
    """Arm hanging (a1 = −Y), forearm forward (β = 90°): ``REST_ROTATION = [−Y, Z, −X]``."""
    assert REST_ROTATION.dtype == F64
    assert_close(REST_ROTATION.T @ REST_ROTATION, torch.eye(3, dtype=F64), 0.0, "orthonormal")
    assert float(torch.linalg.det(REST_ROTATION)) == 1.0
    cols = [[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]]
    assert_close(REST_ROTATION.T, torch.tensor(cols, dtype=F64), 0.0, "columns −Y, Z, −X")
    g = torch.Generator().manual_seed(0)
    lab_rot, lab_shift = random_pose(3, g)
    thx = arm_markers(REST_ROTATION.expand(3, 3, 3), torch.full((3,), math.pi / 2, dtype=F64))
    assert_close(
        thx["wrist"] - thx["elbow"],
        torch.tensor([L2, 0.0, 0.0], dtype=F64),
        1e-9,
        "forearm forward",
    )
    f = frames_from_markers(move(thx, lab_rot, lab_shift), reference="isb")
    assert_close(f.rotations, REST_ROTATION, 1e-9, "rest pose from markers (ISB)")
    assert_close(f.elbow_flexion_deg, torch.tensor(90.0, dtype=F64), 1e-9, "flexion 90°")


def test_convention_isb_thorax_axes() -> None:
    """The thorax markers above give the identity: X forward (IJ ahead of C7), Y up, Z right."""
    t = {k: torch.tensor(v, dtype=F64) for k, v in THORAX.items()}
    assert_close(
        thorax_frame(t["IJ"], t["PX"], t["C7"], t["T8"]),
        torch.eye(3, dtype=F64),
        1e-15,
        "ISB frame",
    )
    g = torch.Generator().manual_seed(1)
    rot, shift = random_pose(4, g)
    moved = {k: (rot @ v.unsqueeze(-1)).squeeze(-1) + shift for k, v in t.items()}
    assert_close(
        thorax_frame(moved["IJ"], moved["PX"], moved["C7"], moved["T8"]),
        rot,
        1e-12,
        "thorax frame is rigidly equivariant",
    )


# ---------------------------------------------------------------- recovery from synthetic markers


@given(scene=scenes())
def test_recovers_rotation_and_flexion_isb(scene: tuple[torch.Tensor, ...]) -> None:
    rot, beta, lab_rot, lab_shift = scene
    f = frames_from_markers(move(arm_markers(rot, beta), lab_rot, lab_shift), reference="isb")
    assert f.reference == "isb" and f.side == "right"
    assert bool(f.valid.all()), f"dropped: {f.drop_counts}"
    assert_close(f.rotations, rot, 1e-9, "R in the ISB thorax frame")
    assert_close(f.elbow_flexion_deg, torch.rad2deg(beta), 1e-9, "elbow flexion (deg)")
    assert_close(f.quaternions, matrix_to_quaternion(rot), 1e-9, "quaternions (canonical)")
    assert bool((f.quaternions[:, 0] >= 0).all())
    assert f.frame_index.tolist() == list(range(rot.shape[0]))


@given(scene=scenes())
def test_recovers_rotation_lab(scene: tuple[torch.Tensor, ...]) -> None:
    """``reference="lab"`` ignores the thorax: the result is ``T_lab · R``."""
    rot, beta, lab_rot, lab_shift = scene
    f = frames_from_markers(move(arm_markers(rot, beta), lab_rot, lab_shift), reference="lab")
    assert f.reference == "lab"
    assert_close(f.rotations, lab_rot @ rot, 1e-9, "R in lab axes")
    assert_close(f.elbow_flexion_deg, torch.rad2deg(beta), 1e-9, "elbow flexion (deg)")


@given(scene=scenes())
def test_convention_left_arm_mirrored(scene: tuple[torch.Tensor, ...]) -> None:
    """A left arm (the right arm mirrored across the thorax's sagittal plane, Z → −Z, then moved
    by any lab pose) gives exactly the right arm's rotation with ``side="left"``."""
    rot, beta, lab_rot, lab_shift = scene
    thx = arm_markers(rot, beta)
    mirrored = {k: v * torch.tensor([1.0, 1.0, -1.0], dtype=F64) for k, v in thx.items()}
    f = frames_from_markers(move(mirrored, lab_rot, lab_shift), side="left", reference="isb")
    assert f.side == "left"
    assert_close(f.rotations, rot, 1e-9, "left arm, ISB: same R as the right-arm original")
    assert_close(f.elbow_flexion_deg, torch.rad2deg(beta), 1e-9, "flexion")
    # without mirroring, the left arm read as a right arm is a different (reflected-handed) frame
    right = frames_from_markers(move(mirrored, lab_rot, lab_shift), side="right", reference="isb")
    assert float((right.rotations - rot).abs().max()) > 1e-3


@given(scene=scenes())
def test_left_arm_lab_uses_lateral_axis(scene: tuple[torch.Tensor, ...]) -> None:
    """In the lab frame the mirror is across the lab's sagittal plane, named by ``lateral_axis``."""
    rot, beta, _, _ = scene
    # lab axes: thorax Z (lateral) → lab x, thorax X → lab y, thorax Y → lab z (a proper rotation)
    perm = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=F64)
    thx = arm_markers(rot, beta)
    mirrored = {k: v * torch.tensor([1.0, 1.0, -1.0], dtype=F64) for k, v in thx.items()}
    n = rot.shape[0]
    lab = move(mirrored, perm.expand(n, 3, 3), torch.zeros(n, 3, dtype=F64))
    f = frames_from_markers(lab, side="left", reference="lab", lateral_axis=0)
    assert_close(f.rotations, perm @ rot, 1e-9, "left arm, lab: mirrored across lab x")


def test_inverted_arm_ambiguity() -> None:
    """``R · Rx(π)`` with flexion ``−β`` puts the elbow and the wrist on exactly the same points as
    ``R`` with flexion ``β``: the markers cannot tell the two apart, so ``frames_from_markers``
    resolves the ambiguity by convention and returns ``R`` (flexion ``β > 0``) for both."""
    g = torch.Generator().manual_seed(2)
    n = 8
    rot = quaternion_to_matrix(random_quaternion(n, generator=g, dtype=F64))
    beta = torch.deg2rad(torch.linspace(25.0, 165.0, n, dtype=F64))
    rx_pi = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=F64))
    a, b = arm_markers(rot, beta), arm_markers(rot @ rx_pi, -beta)
    for k in ("elbow", "wrist"):
        assert_close(a[k], b[k], 1e-9, f"{k} coincides for (R, β) and (R·Rx(π), −β)")
    lab_rot, lab_shift = random_pose(n, g)
    fa = frames_from_markers(move(a, lab_rot, lab_shift), reference="isb")
    fb = frames_from_markers(move(b, lab_rot, lab_shift), reference="isb")
    assert_close(fa.rotations, rot, 1e-9, "R for the original")
    assert_close(fb.rotations, rot, 1e-9, "R (not R·Rx(π)) for the inverted arm")
    assert bool((fb.elbow_flexion_deg > 0).all())
    assert_close(fb.elbow_flexion_deg, torch.rad2deg(beta), 1e-9, "flexion is +β")


def test_accepts_numpy_lists_and_float32() -> None:
    g = torch.Generator().manual_seed(3)
    rot = quaternion_to_matrix(random_quaternion(4, generator=g, dtype=F64))
    m = arm_markers(rot, torch.full((4,), 1.0, dtype=F64))
    ref = frames_from_markers(m)
    as_np = frames_from_markers({k: v.numpy() for k, v in m.items()})
    as_list = frames_from_markers({k: v.tolist() for k, v in m.items()})
    as_f32 = frames_from_markers({k: v.float() for k, v in m.items()})
    for name, f in [("numpy", as_np), ("list", as_list), ("float32", as_f32)]:
        assert f.rotations.dtype == f.quaternions.dtype == F64, name
        assert_close(f.rotations, ref.rotations, 1e-9 if name != "float32" else 1e-5, name)


# ---------------------------------------------------------------- reference selection


def test_reference_auto() -> None:
    m = arm_markers(REST_ROTATION.expand(2, 3, 3), torch.full((2,), 1.0, dtype=F64))
    assert frames_from_markers(m).reference == "isb"
    assert frames_from_markers(m, reference="lab").reference == "lab"
    partial = {k: v for k, v in m.items() if k != "T8"}
    assert frames_from_markers(partial).reference == "lab"


# ---------------------------------------------------------------- dropped frames, counted by reason


def _six_frames() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(4)
    rot = quaternion_to_matrix(random_quaternion(6, generator=g, dtype=F64))
    return arm_markers(
        rot, torch.deg2rad(torch.tensor([90.0, 60.0, 5.0, 120.0, 45.0, 19.0], dtype=F64))
    )


def test_drop_reasons_are_counted() -> None:
    m = _six_frames()
    m["elbow"][1] = math.nan  # missing
    m["IJ"][3, 0] = math.nan  # missing thorax marker
    m["wrist"][4] = m["elbow"][4]  # coincident
    f = frames_from_markers(m, reference="isb")  # frames 2, 5: flexion 5°, 19° < 20°
    straight = "elbow nearly straight (flexion < 20°)"
    assert f.reasons == [
        "",
        "missing marker elbow",
        straight,
        "missing marker IJ",
        "degenerate: shoulder, elbow and wrist coincide",
        straight,
    ]
    assert f.drop_counts == {
        straight: 2,
        "missing marker elbow": 1,
        "missing marker IJ": 1,
        "degenerate: shoulder, elbow and wrist coincide": 1,
    }
    assert f.valid.tolist() == [True, False, False, False, False, False]
    assert (
        f.frame_index.tolist() == [0]
        and f.rotations.shape == (1, 3, 3)
        and f.quaternions.shape == (1, 4)
    )
    assert f.n_frames == 6 and f.elbow_flexion_deg.shape == (6,)
    assert math.isnan(f.elbow_flexion_deg[1]) and math.isnan(f.elbow_flexion_deg[3])
    assert_close(
        f.elbow_flexion_deg[2],
        torch.tensor(5.0, dtype=F64),
        1e-9,
        "flexion kept for dropped frames",
    )
    rep = f.report()
    assert rep == {
        "frames": 6,
        "used": 1,
        "dropped": 5,
        "dropped_by_reason": f.drop_counts,
        "reference": "isb",
        "side": "right",
    }


def test_missing_marker_first_name_wins() -> None:
    m = _six_frames()
    m["shoulder"][0] = math.nan
    m["wrist"][0] = math.nan
    assert frames_from_markers(m).reasons[0] == "missing marker shoulder"


def test_straight_elbow_threshold() -> None:
    m = _six_frames()
    f = frames_from_markers(m, min_elbow_flexion_deg=4.0)
    assert f.valid.tolist() == [True] * 6
    f = frames_from_markers(m, min_elbow_flexion_deg=70.0)
    assert f.valid.tolist() == [True, False, False, True, False, False]
    assert f.drop_counts == {"elbow nearly straight (flexion < 70°)": 4}


@pytest.mark.parametrize("beta_deg", [0.0, 180.0], ids=["straight", "folded"])
def test_collinear_arm_is_dropped(beta_deg: float) -> None:
    """Shoulder, elbow and wrist on one line leave the arm's plane undefined: the frame is dropped
    rather than returned as a singular "rotation" (even with ``min_elbow_flexion_deg=0``)."""
    m = {
        "shoulder": [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
        "elbow": [[0.0, -300.0, 0.0]] * 2,
        "wrist": [
            [250.0, -300.0, 0.0],
            [0.0, -300.0 - 250.0 * math.cos(math.radians(beta_deg)), 0.0],
        ],
    }
    f = frames_from_markers(m, reference="lab", min_elbow_flexion_deg=0.0)
    assert f.valid.tolist() == [True, False], f.reasons
    assert f.reasons[1].startswith("degenerate")
    assert_close(f.rotations[0], REST_ROTATION, 1e-12, "the good frame")


def test_degenerate_thorax_is_dropped() -> None:
    m = _six_frames()
    line = {"IJ": 10.0, "C7": 0.0, "PX": -200.0, "T8": -210.0}  # all four on the Y axis: no plane
    assert set(line) == set(THORAX_MARKERS)
    for k, y in line.items():
        m[k][2] = torch.tensor([0.0, y, 0.0], dtype=F64)
    f = frames_from_markers(m, reference="isb", min_elbow_flexion_deg=0.0)
    assert f.reasons[2] == "degenerate thorax frame (IJ, PX, C7, T8 collinear)"
    assert bool(torch.isfinite(f.rotations).all())


def test_all_frames_dropped_and_empty() -> None:
    m = _six_frames()
    m["wrist"][:] = math.nan
    f = frames_from_markers(m)
    assert (
        f.rotations.shape == (0, 3, 3)
        and f.quaternions.shape == (0, 4)
        and f.frame_index.shape == (0,)
    )
    assert f.drop_counts == {"missing marker wrist": 6}
    empty = frames_from_markers(
        {k: torch.zeros(0, 3, dtype=F64) for k in ("shoulder", "elbow", "wrist")}
    )
    assert empty.n_frames == 0 and empty.rotations.shape[0] == 0


# ---------------------------------------------------------------- argument errors


def test_required_markers() -> None:
    m = _six_frames()
    del m["wrist"]
    with pytest.raises(
        ValueError, match=r"markers: missing wrist \(have: C7, IJ, PX, T8, elbow, shoulder\)"
    ):
        frames_from_markers(m)
    with pytest.raises(ValueError, match=r"markers: missing shoulder, elbow, wrist \(have: none\)"):
        frames_from_markers({})


def test_reference_errors() -> None:
    m = _six_frames()
    for k in ("C7", "T8"):
        del m[k]
    with pytest.raises(
        ValueError, match=r"reference='isb' needs markers IJ, PX, C7, T8; missing C7, T8"
    ):
        frames_from_markers(m, reference="isb")
    with pytest.raises(
        ValueError, match=r"reference: expected 'auto', 'isb' or 'lab', got 'thorax'"
    ):
        frames_from_markers(m, reference="thorax")  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"side": "both"}, r"side: expected 'right' or 'left', got 'both'"),
        ({"min_elbow_flexion_deg": -1.0}, r"min_elbow_flexion_deg: expected a value in \[0, 180\)"),
        (
            {"min_elbow_flexion_deg": 180.0},
            r"min_elbow_flexion_deg: expected a value in \[0, 180\)",
        ),
    ],
)
def test_argument_errors(kwargs: dict[str, object], pattern: str) -> None:
    with pytest.raises(ValueError, match=pattern):
        frames_from_markers(_six_frames(), **kwargs)  # type: ignore[arg-type]


def test_marker_shape_errors() -> None:
    m = _six_frames()
    bad = dict(m, wrist=m["wrist"][:4])
    with pytest.raises(
        ValueError, match=r"markers\['wrist'\]: expected 6 frames like the other markers, got 4"
    ):
        frames_from_markers(bad)
    with pytest.raises(ValueError, match=r"markers\['elbow'\]: expected shape \(\.\.\., 3\)"):
        frames_from_markers(dict(m, elbow=m["elbow"][:, :2]))
    with pytest.raises(
        ValueError, match=r"markers\['elbow'\]: expected shape \(frames, 3\), got \(3,\)"
    ):
        frames_from_markers(dict(m, elbow=m["elbow"][0]))
    with pytest.raises(TypeError, match=r"markers\['shoulder'\]: .*dtype torch.int64"):
        frames_from_markers(dict(m, shoulder=torch.zeros(6, 3, dtype=torch.int64)))


def test_mirror_markers_does_not_modify_input() -> None:
    m = {"a": torch.tensor([[1.0, 2.0, 3.0]], dtype=F64)}
    out = mirror_markers(m, lateral_axis=1)
    assert out["a"].tolist() == [[1.0, -2.0, 3.0]] and m["a"].tolist() == [[1.0, 2.0, 3.0]]


def test_shoulder_frames_is_frozen() -> None:
    f = frames_from_markers(_six_frames())
    assert isinstance(f, ShoulderFrames)
    with pytest.raises(AttributeError):
        f.side = "left"  # type: ignore[misc]
