"""``armtrack limits ...`` end to end in a temporary folder (typer's CliRunner on the real app).

synth → fit → check (a quaternion table and a marker CSV) → eval; expected user mistakes exit
with status 2 and one ``error:`` line; the real recordings in ``../shared/realdata`` either fit
and check or stop with one line naming the problem. Fits use a tiny config (behaviour, not
quality, is tested here).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from armtrack.cli import app
from armtrack.limits import quaternion_to_matrix
from armtrack.limits.io import write_markers_csv
from armtrack.limits.synth import SyntheticSubject

TINY = ["--set", "guided.steps=20", "--set", "guided.refine_rounds=0", "--set", "guided.grid=32"]
FRACTIONS = ("iou", "band_accuracy", "inverted_rejection", "valid_recall", "clamp_success")

runner = CliRunner()


def run(*args: object) -> object:
    return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)


def assert_user_error(result: object, needle: str = "") -> str:
    """Exit status 2 and exactly one ``error: …`` line on stderr (no traceback)."""
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert result.exit_code == 2, (result.exit_code, result.output)
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.output
    assert needle.lower() in lines[0].lower(), lines[0]
    return lines[0]


def arm_markers(q: torch.Tensor) -> dict[str, np.ndarray]:
    """Lab markers (lab = ISB thorax axes, no thorax markers) of shoulder rotations ``q (n, 4)``:
    upper arm 300 mm along a1, forearm 250 mm flexed 90° (along −a3)."""
    r = quaternion_to_matrix(q).numpy()
    shoulder = np.tile([0.0, 1400.0, 200.0], (len(q), 1))
    elbow = shoulder + 300.0 * r[:, :, 0]
    wrist = elbow - 250.0 * r[:, :, 2]
    return {"shoulder": shoulder, "elbow": elbow, "wrist": wrist}


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A small synthetic subject, a marker CSV of valid poses and a model fitted on it."""
    d = tmp_path_factory.mktemp("cli")
    subject = d / "subject"
    r = run("limits", "synth", "-o", subject, "--frames", 1500, "--test-poses", 4000, "--seed", 0)
    assert r.exit_code == 0, r.output
    q = SyntheticSubject().sample_valid(1500, torch.Generator().manual_seed(0))
    trials = d / "valid_poses.csv"
    write_markers_csv(trials, arm_markers(q), np.arange(1, len(q) + 1))
    model = d / "model.json"
    r = run("limits", "fit", trials, "-o", model, *TINY)
    assert r.exit_code == 0, r.output
    return {"dir": d, "subject": subject, "trials": trials, "model": model}


def read_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# ------------------------------------------------------------------------------------ happy path


def test_synth_writes_a_subject(work: dict[str, Path]) -> None:
    names = {p.name for p in work["subject"].iterdir()}
    assert {
        "subject.yaml",
        "trials.csv",
        "trials_truth.npz",
        "test_poses.npz",
        "README.txt",
    } <= names


def test_fit_records_provenance_and_report(work: dict[str, Path]) -> None:
    d = json.loads(work["model"].read_text())
    prov = d["provenance"]
    assert (
        prov["inputs"][0]["path"] == str(work["trials"]) and len(prov["inputs"][0]["sha256"]) == 64
    )
    assert prov["config"]["guided"]["steps"] == 20 and prov["armtrack_version"]
    assert d["fit_report"]["frames"]["used"] == 1500 and d["reference"] == "lab"


def test_fit_several_inputs_and_method(work: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "two.json"
    r = run(
        "limits",
        "fit",
        work["trials"],
        work["trials"],
        "-o",
        out,
        "--method",
        "paper",
        "--set",
        "paper.n_sectors=100",
        "--set",
        "paper.steps_per_round=30",
        "--set",
        "paper.final_steps=30",
    )
    assert r.exit_code == 0, r.output
    d = json.loads(out.read_text())
    assert d["method"] == "paper" and d["fit_report"]["frames"]["frames"] == 3000
    assert len(d["provenance"]["inputs"]) == 2
    assert "frames used" in r.stdout and "primitives" in r.stdout


def test_synth_fit_chain(work: dict[str, Path], tmp_path: Path) -> None:
    """The synthetic subject's own trials (lab markers with thorax markers → ISB) fit."""
    out = tmp_path / "synth_model.json"
    r = run("limits", "fit", work["subject"] / "trials.csv", "-o", out, *TINY)
    if r.exit_code == 2:
        pytest.fail(f"fit on the synthetic trials refused: {r.stderr.strip()}")
    assert r.exit_code == 0 and json.loads(out.read_text())["reference"] == "isb"
    assert "dropped: elbow nearly straight" in r.stdout


def test_check_quaternion_table(work: dict[str, Path], tmp_path: Path) -> None:
    poses = tmp_path / "poses.csv"
    poses.write_text(
        "frame,w,x,y,z\n10,1,0,0,0\n11,0.5,0.5,-0.5,0.5\n12,,0,0,0\n13,0,0,0,0\n14,2,0,0,0\n"
    )
    out = tmp_path / "result.csv"
    r = run("limits", "check", work["model"], poses, "-o", out)
    assert r.exit_code == 0, r.output
    assert out.read_text().splitlines()[0] == "frame,valid,field,distance_deg,reason"
    rows = read_rows(out)
    assert [row["frame"] for row in rows] == ["10", "11", "12", "13", "14"]
    for row in rows[:2]:
        assert row["valid"] in ("0", "1") and row["reason"] == ""
        assert (float(row["distance_deg"]) >= 0) == (row["valid"] == "1")
        assert (float(row["field"]) >= 1.0) == (row["valid"] == "1")
    for row in rows[2:]:
        assert row["valid"] == row["field"] == row["distance_deg"] == "" and row["reason"]
    assert "zero" in rows[3]["reason"] and "unit" in rows[4]["reason"]


def test_check_marker_csv_with_missing_marker(work: dict[str, Path], tmp_path: Path) -> None:
    q = SyntheticSubject().sample_valid(6, torch.Generator().manual_seed(5))
    m = arm_markers(q)
    m["wrist"][2] = np.nan  # frame 3: missing marker
    m["wrist"][4] = m["elbow"][4] + (m["elbow"][4] - m["shoulder"][4]) * 0.8  # frame 5: straight
    poses = tmp_path / "markers.csv"
    write_markers_csv(poses, m, np.arange(1, 7))
    out = tmp_path / "result.csv"
    r = run("limits", "check", work["model"], poses, "-o", out)
    assert r.exit_code == 0, r.output
    rows = read_rows(out)
    assert len(rows) == 6
    assert rows[2]["valid"] == "" and "missing marker wrist" in rows[2]["reason"]
    assert rows[4]["valid"] == "" and "straight" in rows[4]["reason"]
    for i in (0, 1, 3, 5):
        assert rows[i]["valid"] in ("0", "1") and math.isfinite(float(rows[i]["distance_deg"]))


def test_eval_prints_table_and_writes_json(work: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    r = run("limits", "eval", work["model"], "--truth", work["subject"], "--json", out)
    assert r.exit_code == 0, r.output
    assert "iou" in r.stdout and "swing_twist_cone" in r.stdout
    rows = json.loads(out.read_text())["rows"]
    assert [row["model"] for row in rows] == [
        "model",
        "euler_box",
        "swing_twist_cone",
        "nearest_neighbour",
    ]
    for row in rows:
        for k in FRACTIONS:
            assert row[k] is None or 0.0 <= row[k] <= 1.0, (row["model"], k, row[k])


# -------------------------------------------------------------------------------- user mistakes


def test_fit_user_errors(work: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "m.json"
    assert_user_error(run("limits", "fit", tmp_path / "nope.csv", "-o", out), "not found")
    txt = tmp_path / "trials.txt"
    txt.write_text("x")
    assert_user_error(run("limits", "fit", txt, "-o", out), "unsupported file type")
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("guided: [unclosed\n")
    assert_user_error(run("limits", "fit", work["trials"], "-o", out, "--config", bad_yaml), "YAML")
    assert_user_error(
        run("limits", "fit", work["trials"], "-o", out, "--set", "guided.stepz=3"), "unknown key"
    )
    assert_user_error(
        run("limits", "fit", work["trials"], "-o", out, "--method", "magic"), "--method"
    )
    assert_user_error(
        run("limits", "fit", work["trials"], "-o", out, "--markerset", "cmu"),
        "labels not in the file",
    )
    few = tmp_path / "few.csv"
    q = SyntheticSubject().sample_valid(20, torch.Generator().manual_seed(1))
    write_markers_csv(few, arm_markers(q), np.arange(20))
    assert_user_error(run("limits", "fit", few, "-o", out), "too few usable frames")
    assert not out.exists()


def test_check_and_eval_user_errors(work: dict[str, Path], tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "armtrack.limits/joint-limit-model", "schema_version": 1')
    poses = tmp_path / "poses.csv"
    poses.write_text("frame,w,x,y,z\n1,1,0,0,0\n")
    out = tmp_path / "r.csv"
    assert_user_error(run("limits", "check", bad, poses, "-o", out), "not valid JSON")
    assert_user_error(
        run("limits", "check", work["model"], poses, "-o", out, "--side", "left"), "right side"
    )
    assert_user_error(
        run("limits", "check", work["model"], tmp_path / "none.csv", "-o", out), "not found"
    )
    swapped = tmp_path / "swapped.csv"
    swapped.write_text("frame,x,y,z,w\n1,0,0,0,1\n")
    assert_user_error(run("limits", "check", work["model"], swapped, "-o", out), "w, x, y, z")
    assert_user_error(
        run("limits", "eval", work["model"], "--truth", tmp_path / "nothing"), "synth"
    )
    assert not out.exists()


# ------------------------------------------------------------------------------------- real data

REAL = {
    "cmu_c3d": ("cmu_c3d/cmu_02_05.c3d", ["--markerset", "cmu"]),
    "cmu_c3d_left": ("cmu_c3d/cmu_02_05.c3d", ["--markerset", "cmu", "--side", "left"]),
    "pose2sim_trc": ("pose2sim/S00_P00_T01_BalancingTrial_0-100.trc", ["--markerset", "pose2sim"]),
    "pyomeca_trc": ("pyomeca/markers.trc", ["--markerset", "pyomeca"]),
    "pyomeca_c3d": ("pyomeca/markers_analogs.c3d", ["--markerset", "pyomeca"]),
    "cmu_bvh": ("cmu_bvh/131_01.bvh", ["--units", "cmu", "--joint", "RightShoulder"]),
    "aberdeen_trc": (
        "aberdeen_nl001/ABD_NL001_FP03.trc",
        ["--markerset", "aberdeen", "--units", "m"],
    ),
}


@pytest.mark.parametrize("case", list(REAL))
def test_real_files_fit_and_check_or_one_line(realdata: Path, tmp_path: Path, case: str) -> None:
    rel, opts = REAL[case]
    model = tmp_path / "model.json"
    r = run("limits", "fit", realdata / rel, "-o", model, *opts, *TINY)
    if r.exit_code != 0:
        assert_user_error(r)
        return
    out = tmp_path / "check.csv"
    r = run("limits", "check", model, realdata / rel, "-o", out, *opts)
    if r.exit_code != 0:
        assert_user_error(r)
        return
    rows = read_rows(out)
    fit_report = json.loads(model.read_text())["fit_report"]["frames"]
    assert len(rows) == fit_report["frames"]
    assert sum(1 for row in rows if row["valid"] != "") == fit_report["used"]


def test_real_file_without_markerset_says_which_option(realdata: Path, tmp_path: Path) -> None:
    line = assert_user_error(
        run("limits", "fit", realdata / "cmu_c3d/cmu_02_05.c3d", "-o", tmp_path / "m.json"),
        "--markerset",
    )
    assert "TakeoMonday:RSHO" in line


def test_real_small_file_too_few_frames_one_line(realdata: Path, tmp_path: Path) -> None:
    """A real file with fewer usable frames than a model needs: one line saying so."""
    r = run(
        "limits",
        "fit",
        realdata / "pose2sim/S00_P00_T01_BalancingTrial_0-100.trc",
        "-o",
        tmp_path / "m.json",
        "--markerset",
        "pose2sim",
        "--set",
        "min_elbow_flexion_deg=179",
    )
    assert_user_error(r, "too few usable frames")


# ------------------------------------------------------------------------------------ the demo


def test_demo_quick_writes_everything(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    r = run("demo", "--out", out, "--quick")
    assert r.exit_code == 0, r.output
    for name in ("shoulder_model.json", "limits_config.yaml", "limits_eval.json", "limits_eval.md"):
        assert (out / name).is_file(), name
    assert (out / "subject" / "trials.csv").is_file()
    assert (out / "limits_field.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = json.loads((out / "limits_eval.json").read_text())["rows"]
    assert rows[0]["model"] == "model" and len(rows) == 4
    assert "| model" in (out / "limits_eval.md").read_text()
    assert "iou" in r.stdout
    # the upper body, rendered and tracked from its images with and without the model
    up = out / "upper_track"
    for run_dir in ("with_limits", "without_limits"):
        doc = json.loads((up / run_dir / "poses.json").read_text())
        assert [f["frame"] for f in doc["frames"]] == [0, 1, 2], run_dir
    assert set(json.loads((up / "metrics.json").read_text())) == {"with_limits", "without_limits"}
    assert (up / "comparison.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "scenes" / "upper_inverted_arm" / "calibration.yaml").is_file()
    assert "upper body from images alone" in r.stdout and "half-turn" in r.stdout


# ------------------------------------------------------------------------- issue 16 regressions


@pytest.fixture
def threads_seen(monkeypatch: pytest.MonkeyPatch) -> list[object]:
    """Record the thread counts the commands ask for (without changing this process's pools)."""
    import armtrack.threads

    seen: list[object] = []
    monkeypatch.setattr(armtrack.threads, "set_threads", lambda n=None, **kw: seen.append(n) or 1)
    return seen


def test_fit_threads_option_and_progress(
    work: dict[str, Path], tmp_path: Path, threads_seen: list[object]
) -> None:
    r = run("limits", "fit", work["trials"], "-o", tmp_path / "m.json", "--threads", 1, *TINY)
    assert r.exit_code == 0, r.output
    assert threads_seen == [1]
    assert "round 0/1" in r.stderr and "primitives" in r.stderr and "loss" in r.stderr


def test_synth_threads_option(tmp_path: Path, threads_seen: list[object]) -> None:
    args = ("limits", "synth", "-o", tmp_path / "s", "--frames", 100, "--test-poses", 20)
    assert run(*args, "--threads", 2).exit_code == 0 and threads_seen == [2]
    assert run(*args).exit_code == 0 and threads_seen == [2, None]  # None: the default
    r = run(*args, "--threads", 0)
    assert r.exit_code == 2 and "--threads" in r.output


def test_output_that_is_a_folder_is_refused_up_front(work: dict[str, Path], tmp_path: Path) -> None:
    adir = tmp_path / "adir"
    adir.mkdir()
    msg = assert_user_error(run("limits", "check", work["model"], work["trials"], "-o", adir))
    assert "is a folder" in msg and "give a file path" in msg and "Errno" not in msg
    msg = assert_user_error(run("limits", "fit", work["trials"], "-o", adir, *TINY))
    assert "is a folder" in msg and "give a file path" in msg
    msg = assert_user_error(run("limits", "eval", work["model"], "--json", adir))
    assert "is a folder" in msg
    assert list(adir.iterdir()) == []


def test_check_quaternion_table_missing_column(work: dict[str, Path], tmp_path: Path) -> None:
    poses = tmp_path / "q.csv"
    poses.write_text("frame,w,x,y\n1,1,0,0\n")
    msg = assert_user_error(run("limits", "check", work["model"], poses, "-o", tmp_path / "r.csv"))
    assert "quaternion" in msg and "missing column z" in msg and "triplet" not in msg


def test_units_option_on_a_c3d_is_blamed(tmp_path: Path) -> None:
    ezc3d = pytest.importorskip("ezc3d")
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [50]
    c["parameters"]["POINT"]["LABELS"]["value"] = ("shoulder", "elbow", "wrist")
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    c["data"]["points"] = np.ones((4, 3, 5))
    p = tmp_path / "t.c3d"
    c.write(str(p))
    msg = assert_user_error(
        run("limits", "fit", p, "--units", "furlong", "-o", tmp_path / "m.json")
    )
    assert "--units" in msg and "'furlong'" in msg and "POINT:UNITS" not in msg
    assert "mm, cm, dm, m, in" in msg


def test_marker_csv_header_case_and_duplicate_frames(work: dict[str, Path], tmp_path: Path) -> None:
    rows = work["trials"].read_text().splitlines()
    upper = tmp_path / "upper.csv"
    upper.write_text("\n".join([rows[0].upper(), *rows[1:]]) + "\n")
    r = run("limits", "check", work["model"], upper, "-o", tmp_path / "r.csv")
    assert r.exit_code == 0, r.output
    dup = tmp_path / "dup.csv"
    dup.write_text("\n".join([rows[0], rows[1], rows[1], *rows[2:]]) + "\n")
    msg = assert_user_error(run("limits", "check", work["model"], dup, "-o", tmp_path / "d.csv"))
    assert "duplicate frame numbers 1 (lines 2, 3)" in msg
