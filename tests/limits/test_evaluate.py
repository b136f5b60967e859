"""The evaluation against the truth: a perfect model, a trivial one, and the table."""

from __future__ import annotations

import math

import pytest
import torch

from armtrack.limits.evaluate import METRICS, LimitLike, evaluate, format_table
from armtrack.limits.synth import SyntheticSubject, generate_test_poses, write_synthetic_subject


class AcceptAll:
    def contains(self, q: torch.Tensor) -> torch.Tensor:
        return torch.ones(q.shape[:-1], dtype=torch.bool)

    def project(self, q: torch.Tensor) -> torch.Tensor:
        return q


class RejectAllProjectTruth:
    """Rejects everything, but projects with the truth (valid projections it does not accept)."""

    def __init__(self, truth: SyntheticSubject) -> None:
        self.truth = truth

    def contains(self, q: torch.Tensor) -> torch.Tensor:
        return torch.zeros(q.shape[:-1], dtype=torch.bool)

    def project(self, q: torch.Tensor) -> torch.Tensor:
        return self.truth.project(q)


@pytest.fixture(scope="module")
def data():
    truth = SyntheticSubject()
    poses = generate_test_poses(
        truth, seed=0, n_uniform=4000, n_band=400, n_inverted=200, n_valid=200
    )
    return truth, poses


def test_perfect_and_trivial_models(data) -> None:
    truth, poses = data
    rows = evaluate(
        {"accept": AcceptAll(), "reject": RejectAllProjectTruth(truth)},
        data,
        n_uniform_clamp=200,
        include_truth=True,
    )
    by = {r["model"]: r for r in rows}
    assert list(by) == ["accept", "reject", "truth"]
    for r in rows:
        assert set(METRICS) <= set(r)

    t = by["truth"]
    for k in (
        "iou",
        "band_accuracy",
        "inverted_rejection",
        "valid_recall",
        "clamp_success",
        "clamp_lands_inside",
        "uniform_clamp_success",
    ):
        assert t[k] == 1.0, k
    assert t["clamp_excess_ratio"] == pytest.approx(1.0, abs=1e-6)
    assert t["clamp_moved_deg_median"] == pytest.approx(t["clamp_nearest_deg_median"], abs=1e-6)
    assert 0.0 < t["clamp_nearest_deg_median"] <= 20.0

    a = by["accept"]
    valid_fraction = float(poses.subset("uniform").label.double().mean())
    assert a["iou"] == pytest.approx(valid_fraction)
    assert a["band_accuracy"] == 0.5 and a["inverted_rejection"] == 0.0 and a["valid_recall"] == 1.0
    assert a["clamp_success"] == 0.0 and a["clamp_lands_inside"] == 1.0
    assert a["clamp_moved_deg_median"] < 1e-6 and a["clamp_excess_ratio"] < 1e-6
    assert a["clamp_nearest_deg_median"] == t["clamp_nearest_deg_median"]

    r = by["reject"]
    assert r["iou"] == 0.0 and r["band_accuracy"] == 0.5 and r["inverted_rejection"] == 1.0
    assert r["valid_recall"] == 0.0 and r["clamp_success"] == 1.0 and r["clamp_lands_inside"] == 0.0


def test_evaluate_from_a_folder(tmp_path) -> None:
    d = write_synthetic_subject(
        tmp_path / "s", n_frames=300, n_uniform=800, n_band=40, n_inverted=20, n_valid=20
    )
    rows = evaluate({"accept": AcceptAll()}, d, n_uniform_clamp=10)
    assert rows[0]["valid_recall"] == 1.0 and math.isfinite(rows[0]["seconds"])
    rows2 = evaluate({"accept": AcceptAll()}, str(d), n_uniform_clamp=10)
    assert rows2[0]["iou"] == rows[0]["iou"]


def test_evaluate_rejects_bad_arguments(data) -> None:
    with pytest.raises(TypeError, match="data"):
        evaluate({"a": AcceptAll()}, 42)
    with pytest.raises(TypeError, match="contains"):
        evaluate({"a": object()}, data)

    class WrongShape(AcceptAll):
        def contains(self, q: torch.Tensor) -> torch.Tensor:
            return torch.ones(3, dtype=torch.bool)

    with pytest.raises(ValueError, match="shape"):
        evaluate({"w": WrongShape()}, data)


def test_protocol_and_table(data) -> None:
    assert isinstance(AcceptAll(), LimitLike) and isinstance(data[0], LimitLike)
    rows = [
        {"model": "a", "iou": 0.5, "clamp_success": math.nan},
        {"model": "long_name", "iou": 1.0, "clamp_success": 0.25},
    ]
    text = format_table(rows)
    lines = text.splitlines()
    assert len(lines) == 4 and len({len(x) for x in lines}) == 1
    assert "long_name" in text and "nan" in text and "0.250" in text
    assert format_table([]) == ""
