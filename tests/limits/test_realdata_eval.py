"""Models judged on sessions without a truth: cross-validation by time blocks, turned-frame
rejection, coverage, a picture, and ``armtrack limits eval MODEL --data SESSION``. Synthetic
sessions (armtrack.limits.synth) stand in for real ones, so this runs everywhere; the real
recordings of ``../shared/realdata`` are read when present."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from armtrack.cli import app
from armtrack.errors import InputError
from armtrack.limits import workflows as wf
from armtrack.limits.io import write_markers_csv
from armtrack.limits.io.preprocess import read_session_frames
from armtrack.limits.realdata import coverage, evaluate_sessions, format_realdata, turned
from armtrack.limits.rotations import (
    decompose_swing_twist,
    geodesic_angle,
    quaternion_apply,
    quaternion_to_matrix,
)
from armtrack.limits.synth import SyntheticSubject

QUICK = ["guided.steps=20", "guided.refine_rounds=0", "guided.grid=32"]
REALDATA = Path(__file__).resolve().parents[2].parent / "shared" / "realdata"
REAL = [
    (REALDATA / "cmu_c3d" / "cmu_02_05.c3d", "cmu", None),
    (REALDATA / "pyomeca" / "markers_analogs.c3d", "pyomeca", None),
]


def arm_markers(q: torch.Tensor) -> dict[str, np.ndarray]:
    """Lab markers (lab = ISB thorax axes, no thorax markers) of shoulder rotations ``q (n, 4)``:
    upper arm 300 mm along a1, forearm 250 mm flexed 90° (along −a3), 1 mm noise."""
    r = quaternion_to_matrix(q).numpy()
    rng = np.random.default_rng(0)
    shoulder = np.tile([0.0, 1400.0, 200.0], (len(q), 1))
    elbow = shoulder + 300.0 * r[:, :, 0]
    wrist = elbow - 250.0 * r[:, :, 2]
    return {
        k: v + rng.normal(0.0, 1.0, v.shape)
        for k, v in (("shoulder", shoulder), ("elbow", elbow), ("wrist", wrist))
    }


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A synthetic session of 600 valid rotations in time order (elevation rising), lab frame."""
    q = SyntheticSubject().sample_valid(600, torch.Generator().manual_seed(3))
    q = q[torch.argsort(decompose_swing_twist(q)[0])]
    p = tmp_path_factory.mktemp("realdata") / "session.csv"
    write_markers_csv(p, arm_markers(q))
    return p


@pytest.fixture(scope="module")
def model(session: Path):
    return wf.fit_files([session], config=wf.limits_config(None, QUICK))


def test_turned_keeps_the_arm_and_turns_about_it() -> None:
    q = SyntheticSubject().sample_valid(50, torch.Generator().manual_seed(1))
    ex = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64).expand(50, 3)
    for angle in (90.0, 180.0, -90.0):
        t = turned(q, angle)
        assert torch.allclose(quaternion_apply(t, ex), quaternion_apply(q, ex), atol=1e-12)
        assert torch.allclose(
            torch.rad2deg(geodesic_angle(q, t)), torch.tensor(abs(angle), dtype=torch.float64)
        )
    assert torch.allclose(
        geodesic_angle(turned(turned(q, 180.0), 180.0), q),
        torch.zeros(50, dtype=torch.float64),
        atol=1e-6,
    )


def test_cross_validation_by_time_blocks(model, session: Path, tmp_path: Path) -> None:
    res = evaluate_sessions(model, [session], folds=2, figure=tmp_path / "f.png")
    assert res["config"] == model.provenance["config"]  # the folds refit with the model's settings
    used = res["sessions"][0]["used"]
    assert [b["block"] for b in res["blocks"]] == [1, 2]
    assert sum(b["test_frames"] for b in res["blocks"]) == res["overall"]["test_frames"] == used
    assert all(b["train_frames"] + b["test_frames"] == used for b in res["blocks"])
    for row in (*res["blocks"], res["overall"], res["model_on_all"]):
        for k in ("accepted", "half_turn_rejected", "quarter_turn_rejected"):
            assert 0.0 <= row[k] <= 1.0
    assert res["overall"]["half_turn_rejected"] > 0.95
    assert (
        res["model_on_all"]["accepted"] > 0.6 and res["model_on_all"]["half_turn_rejected"] > 0.95
    )
    assert 0.0 < res["coverage"]["fraction"] <= 1.0
    assert (tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"
    text = format_realdata(res)
    assert "| all |" in text and "model, no refit" in text and "coverage:" in text
    json.dumps(res)  # plain data (write_json also handles NaN)


def test_small_coverage_warns(model, session: Path) -> None:
    frames, _, _ = read_session_frames(session, reference="lab")
    few = frames.quaternions[:5]
    cov = coverage(model, few)
    assert cov["fraction"] < 0.3 and "balancing" in cov["warning"]
    assert cov["grid_span"] < 0.01 and "span only" in cov["warning"]
    full = coverage(model, frames.quaternions)
    assert full["fraction"] > cov["fraction"] and full["grid_span"] > cov["grid_span"]


def test_bad_input_is_one_clear_message(model, session: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match="--folds"):
        evaluate_sessions(model, [session], folds=1)
    with pytest.raises(InputError, match="no session files"):
        evaluate_sessions(model, [])
    with pytest.raises(InputError, match="not found"):
        evaluate_sessions(model, [tmp_path / "nope.csv"])
    bare = type(model).from_dict({**model.to_dict(), "provenance": {}})
    with pytest.raises(InputError, match="does not record its fit settings"):
        evaluate_sessions(bare, [session])
    short = tmp_path / "short.csv"
    q = SyntheticSubject().sample_valid(3, torch.Generator().manual_seed(0))
    write_markers_csv(short, arm_markers(q))
    with pytest.raises(InputError, match="fewer than the 5 time blocks"):
        evaluate_sessions(model, [short])


def test_cli_eval_data(model, session: Path, tmp_path: Path) -> None:
    mpath = tmp_path / "m.json"
    model.save(mpath)
    out = tmp_path / "e.json"
    runner = CliRunner()
    r = runner.invoke(
        app,
        [
            "limits",
            "eval",
            str(mpath),
            "--data",
            str(session),
            str(session),
            "--folds",
            "2",
            "--json",
            str(out),
        ],
        catch_exceptions=False,
    )
    assert r.exit_code == 0, r.output
    assert "| all |" in r.stdout and "half turn rejected" in r.stdout
    res = json.loads(out.read_text())
    assert (
        len(res["sessions"]) == 2
        and res["overall"]["test_frames"] == 2 * res["sessions"][0]["used"]
    )
    r = runner.invoke(app, ["limits", "eval", str(mpath), "--data", str(tmp_path / "x.csv")])
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: ")


@pytest.mark.skipif(not REALDATA.is_dir(), reason="../shared/realdata is absent")
@pytest.mark.parametrize(("path", "markerset", "units"), REAL, ids=["cmu", "pyomeca"])
def test_real_sessions_read_with_counted_dropouts(
    path: Path, markerset: str, units: str | None
) -> None:
    frames, _, rep = read_session_frames(path, markerset=markerset, units=units)
    q = rep["preprocessing"]["quality"]
    assert set(q["by_reason"]) == {"zero", "nan", "jump", "segment"}
    assert rep["used"] + sum(rep["dropped_by_reason"].values()) == rep["frames"]
    assert rep["used"] > 400 and frames.reference == "isb"
    assert np.isfinite(frames.quaternions.numpy()).all()
