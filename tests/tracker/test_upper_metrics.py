"""The upper-body metrics on hand-made cases: half turns, backwards elbows, NaN and lost frames."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from armtrack.limits.rotations import compose_swing_twist, quaternion_multiply
from armtrack.tracker.fitting.upper_body import UpperBodySizes
from armtrack.tracker.fitting.upper_kinematics import UpperBodyParams, forward_upper_body
from armtrack.tracker.fitting.upper_metrics import (
    UpperBodyTrack,
    per_frame_errors,
    size_errors,
    upper_body_metrics,
)

F = 6


def _truth() -> tuple[UpperBodyParams, UpperBodyTrack]:
    q = compose_swing_twist(
        torch.full((F, 2), 60.0), torch.full((F, 2), 45.0), torch.full((F, 2), 20.0)
    )
    p = UpperBodyParams(
        thorax_rotvec=torch.zeros(F, 3, dtype=torch.float64),
        thorax_translation_mm=torch.zeros(F, 3, dtype=torch.float64),
        shoulder_q=q,
        elbow_rad=torch.full((F, 2), math.radians(90.0), dtype=torch.float64),
        pronation_rad=torch.zeros(F, 2, dtype=torch.float64),
    )
    return p, UpperBodyTrack.from_fit(p, forward_upper_body(p, UpperBodySizes()))


def _with(p: UpperBodyParams, **kw: torch.Tensor) -> UpperBodyTrack:
    fields = {
        f: getattr(p, f)
        for f in (
            "thorax_rotvec",
            "thorax_translation_mm",
            "shoulder_q",
            "elbow_rad",
            "pronation_rad",
        )
    }
    fields.update(kw)
    q = UpperBodyParams(**fields)
    return UpperBodyTrack.from_fit(q, forward_upper_body(q, UpperBodySizes()))


def test_perfect_fit_scores_zero_and_is_json() -> None:
    _, truth = _truth()
    m = upper_body_metrics(truth, truth, est_sizes=UpperBodySizes(), true_sizes=UpperBodySizes())
    assert m["mpjpe_mm"]["max"] == pytest.approx(0.0, abs=1e-9)
    assert m["thorax_orientation_deg"]["max"] == pytest.approx(0.0, abs=1e-5)
    for side in ("right", "left"):
        arm = m["arms"][side]
        assert arm["shoulder_deg"]["max"] == pytest.approx(0.0, abs=1e-5)
        assert arm["twist_deg"]["frames"] == F and arm["half_turn"]["count"] == 0
        assert arm["inverted"]["rate"] == 0.0
    assert m["sizes"]["max_abs_percent"] == 0.0
    assert m["status"] == {"ok": F}
    json.dumps(m, allow_nan=False)


def test_half_turned_arm_counts_as_a_half_turn() -> None:
    """The upper arm turned 180° about itself (the elbow bent the other way round): a half turn,
    not a backwards elbow."""
    p, truth = _truth()
    rx180 = torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=torch.float64)
    q = p.shoulder_q.clone()
    q[:, 0] = quaternion_multiply(q[:, 0], rx180)
    m = upper_body_metrics(_with(p, shoulder_q=q), truth)
    right, left = m["arms"]["right"], m["arms"]["left"]
    assert right["twist_deg"]["median"] == pytest.approx(180.0)
    assert right["half_turn"] == {"count": F, "frames": F, "rate": 1.0}
    assert right["backwards_elbow"]["count"] == 0 and right["inverted"]["rate"] == 1.0
    assert left["half_turn"]["count"] == 0 and left["inverted"]["rate"] == 0.0
    assert m["half_turn"]["count"] == F and m["half_turn"]["frames"] == 2 * F


def test_backwards_elbow_counts_as_backwards() -> None:
    p, truth = _truth()
    b = p.elbow_rad.clone()
    b[:, 1] = math.radians(-20.0)
    m = upper_body_metrics(_with(p, elbow_rad=b), truth)
    left = m["arms"]["left"]
    assert left["backwards_elbow"]["rate"] == 1.0 and left["half_turn"]["count"] == 0
    assert left["inverted"]["rate"] == 1.0
    assert left["elbow_deg"]["mean"] == pytest.approx(110.0)
    assert m["arms"]["right"]["backwards_elbow"]["count"] == 0


def test_twist_only_scored_where_observable() -> None:
    p, _ = _truth()
    b = p.elbow_rad.clone()
    b[:2] = math.radians(10.0)  # nearly straight: twist not observable
    t2 = _with(p, elbow_rad=b)
    m = upper_body_metrics(t2, t2)
    assert m["arms"]["right"]["twist_deg"]["frames"] == F - 2
    assert m["arms"]["right"]["half_turn"]["frames"] == F - 2
    assert m["arms"]["right"]["shoulder_deg"]["frames"] == F


def test_nan_rows_and_lost_frames_are_ignored() -> None:
    p, truth = _truth()
    est = _with(p, thorax_translation_mm=torch.tensor([[5.0, 0.0, 0.0]] * F, dtype=torch.float64))
    jt = truth.joints_mm.copy()
    jt[0] = np.nan  # no truth on frame 0
    qt = truth.shoulder_q.copy()
    qt[0] = np.nan
    truth_nan = UpperBodyTrack(jt, truth.T_world_thorax, qt, truth.elbow_rad, truth.pronation_rad)
    je = est.joints_mm.copy()
    je[1] = np.nan  # lost frame: no estimate
    est_nan = UpperBodyTrack(
        je, est.T_world_thorax, est.shoulder_q, est.elbow_rad, est.pronation_rad
    )
    status = ["ok", "lost"] + ["ok"] * (F - 2)
    m = upper_body_metrics(est_nan, truth_nan, status=status)
    assert m["mpjpe_mm"] == {
        "frames": F - 2,
        "mean": pytest.approx(5.0),
        "median": pytest.approx(5.0),
        "p95": pytest.approx(5.0),
        "max": pytest.approx(5.0),
    }
    assert m["thorax_position_mm"]["frames"] == F - 1  # the lost frame is excluded
    assert m["arms"]["right"]["shoulder_deg"]["frames"] == F - 2
    assert m["status"] == {"ok": F - 1, "lost": 1} and m["frames_scored"] == F - 1
    json.dumps(m, allow_nan=False)
    # a no_data frame carries the last pose (finite, wrong): left out as well, counted
    carried = upper_body_metrics(est, truth, status=["ok", "no_data"] + ["ok"] * (F - 2))
    assert carried["status"] == {"ok": F - 1, "no_data": 1} and carried["frames_scored"] == F - 1
    assert carried["mpjpe_mm"]["frames"] == F - 1
    assert upper_body_metrics(est, truth)["mpjpe_mm"]["frames"] == F
    # no frame at all: summaries are None, not NaN
    empty = upper_body_metrics(est_nan, truth_nan, status=["lost"] * F)
    assert empty["mpjpe_mm"]["mean"] is None and empty["arms"]["left"]["half_turn"]["rate"] is None
    json.dumps(empty, allow_nan=False)


def test_pronation_and_size_errors() -> None:
    p, truth = _truth()
    pr = p.pronation_rad.clone()
    pr[:, 0] = math.radians(350.0)  # −10° wrapped
    errs = per_frame_errors(_with(p, pronation_rad=pr), truth)
    assert np.allclose(errs["pronation_deg"][:, 0], 10.0)
    e = size_errors({"upper_arm_length_mm": 330.0, "forearm_length_mm": 250.0}, UpperBodySizes())
    assert e["percent"] == {
        "forearm_length_mm": pytest.approx(-100 * 10 / 260),
        "upper_arm_length_mm": pytest.approx(10.0),
    }
    assert e["max_abs_percent"] == pytest.approx(10.0)


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(ValueError, match=r"joints_mm: expected shape \(frames, 6, 3\)"):
        UpperBodyTrack(joints_mm=np.zeros((3, 5, 3)))
    with pytest.raises(ValueError, match="frames like the other"):
        UpperBodyTrack(joints_mm=np.zeros((3, 6, 3)), elbow_rad=np.zeros((2, 2)))
    _, truth = _truth()
    with pytest.raises(ValueError, match="status: expected"):
        upper_body_metrics(truth, truth, status=["ok"])
