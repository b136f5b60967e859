"""Hip frames (ISB pelvis, thigh), hip-centre regressions, marker sets and hip fits."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from armtrack.errors import InputError
from armtrack.limits import workflows as wf
from armtrack.limits.frames import mirror_markers
from armtrack.limits.io import read_markers
from armtrack.limits.io.markerset import load_markerset
from armtrack.limits.joints import (
    hip_centres,
    hip_frames_from_markers,
    joint_reading,
    pelvis_frame,
    resolve_joint,
)
from armtrack.limits.model import JointLimitModel

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "realdata"
C3D = REAL / "cmu_c3d" / "cmu_02_05.c3d"
BVH = REAL / "cmu_bvh" / "131_01.bvh"
QUICK = ["guided.steps=40", "guided.refine_rounds=0", "guided.max_samples=1500"]


def _t(*v: float) -> torch.Tensor:
    return torch.tensor([v], dtype=torch.float64)


def _pelvis() -> dict[str, torch.Tensor]:
    return {
        "RASIS": _t(0, 0, 120),
        "LASIS": _t(0, 0, -120),
        "RPSIS": _t(-150, 0, 40),
        "LPSIS": _t(-150, 0, -40),
    }


def _random_markers(n: int = 64, seed: int = 0) -> dict[str, torch.Tensor]:
    """A pelvis rotated at random, with a right thigh and a flexed knee."""
    g = torch.Generator().manual_seed(seed)
    from armtrack.limits.rotations import axis_angle_to_quaternion, quaternion_to_matrix

    rot = quaternion_to_matrix(
        axis_angle_to_quaternion(torch.randn(n, 3, generator=g, dtype=torch.float64))
    )
    local = {**{k: v[0] for k, v in _pelvis().items()}}
    local["knee"] = torch.tensor([0.0, -480.0, 80.0], dtype=torch.float64)
    local["ankle"] = torch.tensor([-150.0, -880.0, 80.0], dtype=torch.float64)
    local["knee"] = local["knee"] + torch.randn(n, 3, generator=g, dtype=torch.float64) * 60
    shift = torch.randn(n, 3, generator=g, dtype=torch.float64) * 500
    return {k: (rot @ v.expand(n, 3)[..., None])[..., 0] + shift for k, v in local.items()}


def test_pelvis_frame_isb_axes() -> None:
    f = pelvis_frame(*(_pelvis()[k] for k in ("RASIS", "LASIS", "RPSIS", "LPSIS")))[0]
    assert torch.allclose(f, torch.eye(3, dtype=torch.float64))  # X forward, Y up, Z right


@pytest.mark.parametrize(
    ("method", "expect"),
    [
        # PW = 240, PD = 150 mm: Harrington 2007 x = -0.24 PD - 9.9, y = -0.30 PW - 10.9,
        # z = 0.33 PW + 7.3; Bell 1990 x = -0.19 PW, y = -0.30 PW, z = 0.36 PW
        ("harrington", (-0.24 * 150 - 9.9, -0.30 * 240 - 10.9, 0.33 * 240 + 7.3)),
        ("bell", (-0.19 * 240, -0.30 * 240, 0.36 * 240)),
    ],
)
def test_hip_centre_regressions(method: str, expect: tuple[float, float, float]) -> None:
    p = _pelvis()
    r, lft = hip_centres(p["RASIS"], p["LASIS"], p["RPSIS"], p["LPSIS"], method)
    assert r[0].tolist() == pytest.approx(list(expect))
    assert lft[0].tolist() == pytest.approx([expect[0], expect[1], -expect[2]])


def test_thigh_frame_orthonormal_right_handed_and_neutral() -> None:
    m = {**_pelvis(), "knee": _t(-45.9, -480, 86.5), "ankle": _t(-150, -880, 86.5)}
    f = hip_frames_from_markers(m)
    assert f.joint == "hip" and f.reference == "isb" and f.valid.all()
    assert torch.allclose(f.rotations[0], torch.eye(3, dtype=torch.float64), atol=1e-12)
    r = hip_frames_from_markers(_random_markers()).rotations
    eye = torch.eye(3, dtype=torch.float64).expand_as(r)
    assert torch.allclose(r.transpose(-1, -2) @ r, eye, atol=1e-10)
    assert torch.allclose(torch.linalg.det(r), torch.ones(len(r), dtype=torch.float64))


def test_rotation_is_invariant_to_the_lab_pose() -> None:
    a = hip_frames_from_markers(_random_markers(seed=1))
    m = _random_markers(seed=1)
    q = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64)
    b = hip_frames_from_markers({k: v @ q.T + 30.0 for k, v in m.items()})
    assert torch.allclose(a.rotations, b.rotations, atol=1e-10)


def test_left_mirrored_equals_right() -> None:
    right = _random_markers(seed=2)
    mirrored = mirror_markers(right)
    swap = {"RASIS": "LASIS", "LASIS": "RASIS", "RPSIS": "LPSIS", "LPSIS": "RPSIS"}
    left = {swap.get(k, k): v for k, v in mirrored.items()}
    a, b = hip_frames_from_markers(right), hip_frames_from_markers(left, side="left")
    assert b.side == "left" and torch.allclose(a.rotations, b.rotations, atol=1e-10)


def test_dropped_frames_counted() -> None:
    m = _random_markers(n=5, seed=3)
    m["RPSIS"][1] = math.nan
    m["ankle"][2] = (
        m["knee"][2]
        + (m["knee"][2] - m["RASIS"][2]) * 0
        + (m["knee"][2] - hip_centres(m["RASIS"], m["LASIS"], m["RPSIS"], m["LPSIS"])[0][2])
    )  # the shank continues the thigh: a straight knee
    f = hip_frames_from_markers(m)
    assert f.drop_counts == {"missing marker RPSIS": 1, "knee nearly straight (flexion < 10°)": 1}
    assert f.frame_index.tolist() == [0, 3, 4]
    left = hip_frames_from_markers({**m, "LPSIS": m["RPSIS"], "RPSIS": m["LPSIS"]}, side="left")
    assert "missing marker LPSIS" in left.drop_counts


def test_missing_markers_name_the_fix() -> None:
    with pytest.raises(ValueError, match=r"missing ankle.*--markerset"):
        hip_frames_from_markers({**_pelvis(), "knee": _t(0, -400, 80)})
    with pytest.raises(ValueError, match="reference='isb' for the hip needs"):
        hip_frames_from_markers(
            {"RHJC": _t(0, 0, 0), "knee": _t(0, -4, 0), "ankle": _t(1, -8, 0)}, reference="isb"
        )


def test_resolve_joint_keeps_the_bvh_meaning() -> None:
    assert resolve_joint(None) == ("shoulder", None)
    assert resolve_joint("HIP") == ("hip", None)
    assert resolve_joint("RightShoulder") == ("shoulder", "RightShoulder")
    with pytest.raises(InputError, match="--bvh-joint"):
        resolve_joint("RightShoulder", "RightHip")


def test_markersets_resolve_per_joint() -> None:
    cmu = load_markerset("cmu", side="left", joint="hip").entries
    assert cmu == {
        "RASIS": ["RFWT"],
        "LASIS": ["LFWT"],
        "RPSIS": ["RBWT"],
        "LPSIS": ["LBWT"],
        "knee": ["LKNE"],
        "ankle": ["LANK"],
    }
    assert "knee" not in load_markerset("cmu").entries  # the shoulder keeps its own names
    isb = load_markerset("isb", side="right", joint="hip").entries
    assert isb["knee"] == ["RFLE", "RFME"] and isb["RASIS"] == ["RASI"]


def _hip_model(tmp_path: Path, side: str, inputs: list[Path], **kw: object) -> JointLimitModel:
    cfg = wf.limits_config(None, QUICK)
    model = wf.fit_files(inputs, config=cfg, side=side, joint="hip", **kw)  # type: ignore[arg-type]
    out = tmp_path / f"hip_{side}.json"
    model.save(out)
    d = json.loads(out.read_text())
    assert d["joint"] == "hip" and d["side"] == side and "thigh" in d["frame_convention"]
    back = JointLimitModel.load(out)
    assert back.joint == "hip" and back.side == side
    return back


def test_fit_markers_and_refusals(tmp_path: Path) -> None:
    m = _random_markers(n=200, seed=4)
    model = JointLimitModel.fit_markers(
        m, {"guided": {"steps": 40, "refine_rounds": 0}}, joint="hip"
    )
    assert model.joint == "hip" and model.reference == "isb"
    assert bool(model.contains(hip_frames_from_markers(m).quaternions).float().mean() > 0.7)
    model.save(tmp_path / "m.json")
    with pytest.raises(InputError, match="synthetic truth exists only for the shoulder"):
        wf.evaluate_model(model, tmp_path)
    from armtrack.tracker.stages.models import ModelMismatchError, load_limits_model

    with pytest.raises(ModelMismatchError, match=r"hip joint.*needs a shoulder model"):
        load_limits_model(tmp_path / "m.json")
    d = json.loads((tmp_path / "m.json").read_text())
    d["joint"] = "knee"
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(InputError, match="joint must be one of shoulder, hip"):
        JointLimitModel.load(tmp_path / "bad.json")


needs_real = pytest.mark.skipif(not REAL.is_dir(), reason="../shared/realdata not available")


@needs_real
def test_cmu_c3d_hip_markers() -> None:
    how = joint_reading(C3D, "hip", markerset="cmu", side="right")
    d = read_markers(C3D, side="right", **how)
    assert d.labels["RASIS"] == ["TakeoMonday:RFWT"] and d.labels["knee"] == ["TakeoMonday:RKNE"]
    f = hip_frames_from_markers(d.markers)
    assert f.reference == "isb" and int(f.valid.sum()) > 1000


@needs_real
def test_cmu_bvh_hip_chain_and_markerset() -> None:
    how = joint_reading(BVH, "hip", side="left")
    assert how["markerset"].entries == {
        "RHJC": ["RightHip"],
        "LHJC": ["LeftHip"],
        "pelvis": ["Hips"],
        "knee": ["LeftKnee"],
        "ankle": ["LeftAnkle"],
    }
    a = read_markers(BVH, side="left", units="cmu", **how)
    b = read_markers(
        BVH, side="left", units="cmu", **joint_reading(BVH, "hip", markerset="cmu_bvh", side="left")
    )
    assert all(
        torch.equal(torch.as_tensor(a.markers[k]), torch.as_tensor(b.markers[k])) for k in a.markers
    )
    assert hip_frames_from_markers(a.markers, side="left").reference == "skeleton"


@needs_real
@pytest.mark.parametrize("side", ["right", "left"])
def test_fit_hip_from_cmu_bvh(tmp_path: Path, side: str) -> None:
    model = _hip_model(tmp_path, side, [BVH], units="cmu")
    fr = model.fit_report["frames"]
    assert model.reference == "skeleton" and fr["used"] + fr["dropped"] == 994
    rows = wf.check_file(model, BVH, units="cmu", side=side, joint="hip")
    assert len(rows) == 994 and sum(1 for r in rows if r[1] == 1) > 0.3 * fr["used"]
    with pytest.raises(InputError, match="the model is for the hip joint"):
        wf.check_file(model, BVH, units="cmu", side=side, joint="shoulder")


@needs_real
def test_fit_hip_from_cmu_c3d_cli(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from armtrack.cli import app

    out = tmp_path / "hip.json"
    args = [
        "limits",
        "fit",
        str(C3D),
        "--joint",
        "hip",
        "--side",
        "left",
        "--markerset",
        "cmu",
        "-o",
        str(out),
    ]
    for s in QUICK:
        args += ["--set", s]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert d["joint"] == "hip" and d["side"] == "left" and d["reference"] == "isb"
    assert d["fit_report"]["frames"]["frames"] == 1854
