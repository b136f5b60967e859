"""The experiment report (``armtrack.tracker.experiments.report``) on a synthetic RUNS folder with known numbers.

The fixture has 4 scenes (2 inverted-arm, 2 reach) × 3 settings (``none``, ``both``, ``elbow``):
one failed run, one pending run and one done run whose ``metrics.json`` is missing. Expected
numbers are computed here from the fixture's own table, independently of the module.
"""

from __future__ import annotations

import base64
import csv
import json
import math
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from armtrack.tracker.experiments.report import (
    METRIC_COLUMNS,
    ReportError,
    build_report,
    compare_settings,
    read_runs,
)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
SCENES = {"ia_a": "inverted_arm", "ia_b": "inverted_arm", "reach_a": "reach", "reach_b": "reach"}
SETTINGS = ("none", "both", "elbow")
OVERRIDES = ("fit.prior", "fit.shoulder_weight")
FAILED = "reach_b__elbow"
PENDING = "reach_b__both"
NO_METRICS_JSON = "ia_b__elbow"
ERROR = "RuntimeError: fit diverged at frame 7 | cost nan"
FRAMES = 20

# (inverted_fraction, wrist median mm, elbow median mm, twist median flexed deg) per run.
GOOD = {
    ("ia_a", "none"): (0.50, 4.5, 1.1, 90.4),
    ("ia_b", "none"): (0.60, 4.7, 1.3, 80.0),
    ("reach_a", "none"): (0.00, 2.9, 3.0, 0.5),
    ("reach_b", "none"): (0.00, 3.1, 2.8, 0.7),
    ("ia_a", "both"): (0.00, 5.0, 1.5, 1.1),
    ("ia_b", "both"): (0.05, 5.1, 1.6, 1.4),
    ("reach_a", "both"): (0.00, 3.0, 3.1, 0.5),
    ("ia_a", "elbow"): (0.02, 4.5, 1.1, 1.1),
    ("ia_b", "elbow"): (0.10, 4.9, 1.2, 2.0),
    ("reach_a", "elbow"): (0.00, 2.8, 2.9, 0.6),
}
# The same with a harmful "both" prior: more inverted frames and larger errors than "none".
WORSE = {
    **GOOD,
    ("ia_a", "both"): (0.90, 9.0, 4.0, 120.0),
    ("ia_b", "both"): (0.85, 9.5, 4.2, 110.0),
    ("reach_a", "both"): (0.30, 7.0, 6.0, 40.0),
}
FIT_S = {"none": 1.0, "both": 2.0, "elbow": 1.5}  # fit seconds per run of 20 frames


def run_id(scene: str, setting: str) -> str:
    return f"{scene}__{setting}"


def status_of(rid: str) -> str:
    return {FAILED: "failed", PENDING: "pending"}.get(rid, "done")


def metrics_row(values: tuple[float, float, float, float]) -> dict[str, float]:
    inv, wrist, elbow, twist_flexed = values
    return {
        "frames": FRAMES,
        "inverted_fraction": inv,
        "inverted_fraction_flexed": min(1.0, inv * 1.5),
        "twist_error_deg_median": twist_flexed * 0.8,
        "twist_error_deg_p95": twist_flexed * 1.5 + 1,
        "twist_error_deg_median_flexed": twist_flexed,
        "elbow_error_mm_median": elbow,
        "wrist_error_mm_median": wrist,
        "wrist_error_mm_p95": wrist * 2,
        "elbow_flexion_error_deg_median": 1.0,
    }


def per_frame(values: tuple[float, float, float, float], seed: int) -> dict[str, list[float]]:
    rng = np.random.default_rng(seed)
    inv, wrist, elbow, twist = values
    flex = np.linspace(-5, 120, FRAMES)
    tw = np.abs(rng.normal(twist, 1.0 + 0.1 * twist, FRAMES))
    tw[: int(inv * FRAMES)] = 170.0
    return {
        "frame": list(range(FRAMES)),
        "twist_error_deg": tw.round(3).tolist(),
        "elbow_error_mm": np.abs(rng.normal(elbow, 0.5, FRAMES)).round(3).tolist(),
        "wrist_error_mm": np.abs(rng.normal(wrist, 1.0, FRAMES)).round(3).tolist(),
        "elbow_flexion_deg": (flex + rng.normal(0, 2, FRAMES)).round(3).tolist(),
        "true_elbow_flexion_deg": flex.round(3).tolist(),
    }


def make_runs(root: Path, table: dict = GOOD) -> Path:
    """Write a RUNS folder with summary.csv, timings.csv, experiment.yaml and metrics.json files."""
    root.mkdir(parents=True, exist_ok=True)
    header = [
        "run_id",
        "scene",
        "motion",
        "rig",
        "noise_sigma",
        "seed",
        "setting",
        *OVERRIDES,
        "status",
        *METRIC_COLUMNS,
        "error",
    ]
    rows, timings = [], []
    ids = sorted(run_id(sc, st) for sc in SCENES for st in SETTINGS)
    for i, rid in enumerate(ids):
        scene, setting = rid.split("__")
        status = status_of(rid)
        row = {
            "run_id": rid,
            "scene": scene,
            "motion": SCENES[scene],
            "rig": "two_pairs",
            "noise_sigma": "1.0",
            "seed": "0",
            "setting": setting,
            "fit.prior": setting,
            "fit.shoulder_weight": "1.0",
            "status": status,
            "error": ERROR if status == "failed" else "",
        }
        if status == "done":
            values = table[(scene, setting)]
            row.update({k: repr(v) for k, v in metrics_row(values).items()})
            if rid != NO_METRICS_JSON:
                d = root / "runs" / rid
                d.mkdir(parents=True)
                m = {**metrics_row(values), "per_frame": per_frame(values, i)}
                (d / "metrics.json").write_text(json.dumps(m))
        rows.append(row)
        if status != "pending":
            cached = scene == "reach_a"
            timings.append(
                {
                    "run_id": rid,
                    "scene": scene,
                    "setting": setting,
                    "render_s": "0" if cached else "4.0",
                    "render_frames": str(FRAMES),
                    "stereo_s": "0" if cached else "2.0",
                    "stereo_frames": str(FRAMES),
                    "fit_s": repr(FIT_S[setting]),
                    "fit_frames": str(FRAMES),
                    "fit_fps": repr(FRAMES / FIT_S[setting]),
                    "attempts": "2" if rid == FAILED else "1",
                }
            )
    with open(root / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, header, restval="")
        w.writeheader()
        w.writerows(rows)
    with open(root / "timings.csv", "w", newline="") as f:
        w = csv.DictWriter(f, list(timings[0]))
        w.writeheader()
        w.writerows(timings)
    (root / "experiment.yaml").write_text(
        "name: limits_ablation\ndescription: Which joint-limit prior stops the inverted arm?\n"
        "scenes: [ia_a, ia_b, reach_a, reach_b]\n"
    )
    return root


def table_after(md: str, heading: str) -> list[dict[str, str]]:
    """The first Markdown table after the line ``heading``, as a list of row dicts."""
    lines = md.splitlines()
    start = lines.index(heading)
    rows: list[list[str]] = []
    for line in lines[start + 1 :]:
        if line.startswith("|"):
            cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]
            rows.append(cells)
        elif rows:
            break
    header, body = rows[0], [r for r in rows[2:]]
    return [dict(zip(header, r, strict=True)) for r in body]


def done_values(table: dict, setting: str, motion: str | None = None) -> list[dict[str, float]]:
    return [
        metrics_row(v)
        for (sc, st), v in sorted(table.items())
        if st == setting
        and status_of(run_id(sc, st)) == "done"
        and (motion is None or SCENES[sc] == motion)
    ]


@pytest.fixture
def runs_dir(tmp_path: Path) -> Path:
    return make_runs(tmp_path / "RUNS")


@pytest.fixture
def built(runs_dir: Path) -> tuple[Path, list[Path]]:
    return runs_dir, build_report(runs_dir)


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Path]]:
    """One report built for the read-only tests (they must not modify it)."""
    runs_dir = make_runs(tmp_path_factory.mktemp("report") / "RUNS")
    return runs_dir, build_report(runs_dir)


def test_read_runs_keeps_failed_pending_and_missing_metrics(runs_dir: Path) -> None:
    runs = read_runs(runs_dir)
    assert [r.run_id for r in runs.runs] == sorted(run_id(s, t) for s in SCENES for t in SETTINGS)
    assert (runs.count("done"), runs.count("failed"), runs.count("pending")) == (10, 1, 1)
    assert runs.name == "limits_ablation"
    assert runs.override_keys == OVERRIDES
    by_id = {r.run_id: r for r in runs.runs}
    assert by_id[FAILED].error == ERROR
    assert all(math.isnan(v) for v in by_id[PENDING].metrics.values())
    assert by_id[PENDING].timing is None
    assert by_id[NO_METRICS_JSON].per_frame is None
    assert "missing" in by_id[NO_METRICS_JSON].per_frame_problem
    assert by_id[NO_METRICS_JSON].metrics["wrist_error_mm_median"] == GOOD[("ia_b", "elbow")][1]
    ok = by_id["ia_a__both"]
    assert ok.per_frame is not None and ok.per_frame["twist_error_deg"].shape == (FRAMES,)
    assert dict(ok.overrides) == {"fit.prior": "both", "fit.shoulder_weight": "1.0"}
    assert runs.settings("none") == ["none", "both", "elbow"]


def test_files_exist_and_pngs_decode(report: tuple[Path, list[Path]]) -> None:
    from matplotlib.image import imread

    runs_dir, paths = report
    names = sorted(p.relative_to(runs_dir).as_posix() for p in paths)
    assert names == [
        "report.html",
        "report.md",
        "report/errors_by_setting.png",
        "report/inverted_by_motion.png",
        "report/speed_by_stage.png",
        "report/twist_vs_flexion.png",
    ]
    for p in paths:
        if p.suffix != ".png":
            continue
        data = p.read_bytes()
        assert data[:8] == PNG_SIGNATURE, p
        assert len(data) > 10_000, (p, len(data))
        img = imread(p)
        assert img.shape[0] > 200 and img.shape[1] > 300, (p, img.shape)
        assert img[..., :3].std() > 0.05, f"{p} looks blank"
    md = (runs_dir / "report.md").read_text()
    for p in paths:
        if p.suffix == ".png":
            assert f"](report/{p.name})" in md


def test_setting_table_has_the_aggregated_numbers(report: tuple[Path, list[Path]]) -> None:
    runs_dir, _ = report
    md = (runs_dir / "report.md").read_text()
    rows = {r["setting"]: r for r in table_after(md, "## Per setting (over all scenes)")}
    assert list(rows) == ["`none`", "`both`", "`elbow`"], "baseline first, then by name"
    for setting in SETTINGS:
        d = done_values(GOOD, setting)
        row = rows[f"`{setting}`"]
        ids = [run_id(sc, setting) for sc in SCENES]
        assert row["done"] == str(len(d))
        assert row["failed"] == str(sum(status_of(i) == "failed" for i in ids))
        assert row["pending"] == str(sum(status_of(i) == "pending" for i in ids))
        inv = 100 * sum(m["inverted_fraction"] for m in d) / len(d)
        assert row["inverted (%)"] == f"{inv:.1f}"
        for col, key in (
            ("twist median (°)", "twist_error_deg_median"),
            ("twist median, flexed (°)", "twist_error_deg_median_flexed"),
            ("elbow median (mm)", "elbow_error_mm_median"),
            ("wrist median (mm)", "wrist_error_mm_median"),
        ):
            assert row[col] == f"{np.median([m[key] for m in d]):.2f}", (setting, col)
        n_done = len(d)  # every done run has timings in the fixture
        assert row["fit rate (frames/s)"] == f"{n_done * FRAMES / (n_done * FIT_S[setting]):.1f}"


def test_motion_tables(report: tuple[Path, list[Path]]) -> None:
    runs_dir, _ = report
    md = (runs_dir / "report.md").read_text()
    inv = {r["motion"]: r for r in table_after(md, "### Inverted frames, mean over scenes (%)")}
    wrist = {
        r["motion"]: r for r in table_after(md, "### Wrist error, median of the runs' medians (mm)")
    }
    assert list(inv) == ["inverted_arm", "reach"]
    for motion in ("inverted_arm", "reach"):
        for setting in SETTINGS:
            d = done_values(GOOD, setting, motion)
            n = sum(m == motion for m in SCENES.values())
            suffix = "" if len(d) == n else f" ({len(d)}/{n} done)"
            want_inv = 100 * np.mean([m["inverted_fraction"] for m in d])
            want_wrist = np.median([m["wrist_error_mm_median"] for m in d])
            assert inv[motion][f"`{setting}`"] == f"{want_inv:.1f}{suffix}"
            assert wrist[motion][f"`{setting}`"] == f"{want_wrist:.2f}{suffix}"
    assert inv["reach"]["`both`"].endswith("(1/2 done)")


def helps_rows(md: str) -> dict[tuple[str, str], dict[str, str]]:
    return {(r["motion"], r["setting"]): r for r in table_after(md, "## Does the prior help?")}


def expected_delta(table: dict, setting: str, motion: str, idx: int, scale: float) -> float:
    """Mean over scenes of the motion with both runs done of scale × (setting − none)."""
    d = [
        scale * (table[(sc, setting)][idx] - table[(sc, "none")][idx])
        for sc, m in sorted(SCENES.items())
        if m == motion
        and (sc, setting) in table
        and status_of(run_id(sc, setting)) == "done"
        and status_of(run_id(sc, "none")) == "done"
    ]
    return float(np.mean(d))


def test_prior_helps_and_the_verdict_flips_when_it_is_worse(tmp_path: Path) -> None:
    good = make_runs(tmp_path / "good", GOOD)
    worse = make_runs(tmp_path / "worse", WORSE)
    build_report(good, formats=("md",))
    build_report(worse, formats=("md",))
    g = helps_rows((good / "report.md").read_text())
    w = helps_rows((worse / "report.md").read_text())
    row = g[("inverted_arm", "`both`")]
    assert row["pairs"] == "2"
    assert (
        row["Δ inverted frames (pp)"]
        == f"{expected_delta(GOOD, 'both', 'inverted_arm', 0, 100):+.1f}"
    )
    for col, idx in (("Δ wrist error (mm)", 1), ("Δ elbow error (mm)", 2)):
        assert row[col] == f"{expected_delta(GOOD, 'both', 'inverted_arm', idx, 1):+.2f}", col
    assert (
        row["Δ twist error on flexed frames (°)"]
        == f"{expected_delta(GOOD, 'both', 'inverted_arm', 3, 1):+.2f}"
    )
    assert row["verdict"] == "helps"
    assert g[("reach", "`both`")]["pairs"] == "1"  # reach_b__both is pending
    assert g[("reach", "`both`")]["verdict"] == "no clear change"
    # paired: reach_a only (reach_b__both is pending), not all of "none"'s reach runs
    assert g[("reach", "`both`")]["Δ wrist error (mm)"] == (
        f"{expected_delta(GOOD, 'both', 'reach', 1, 1):+.2f}"
    )
    assert w[("inverted_arm", "`both`")]["verdict"] == "hurts"
    assert w[("reach", "`both`")]["verdict"] == "hurts"
    assert w[("all", "`both`")]["verdict"] == "hurts"
    assert g[("all", "`both`")]["verdict"] == "helps"
    # the failed reach_b__elbow leaves one reach pair
    assert g[("reach", "`elbow`")]["pairs"] == "1"
    good_md = (good / "report.md").read_text()
    assert "`both` vs `none` on inverted_arm (2 paired scenes): **helps**" in good_md
    assert (
        "`both` vs `none` on inverted_arm (2 paired scenes): **hurts**"
        in (worse / "report.md").read_text()
    )
    assert "(1 paired scene): **no clear change**" in good_md
    assert "1 scene without a done run of both settings left out." in good_md


def test_compare_settings_tolerances_and_mixed(runs_dir: Path) -> None:
    runs = read_runs(runs_dir)
    comps = {(c.motion, c.setting): c for c in compare_settings(runs, "none")}
    assert sorted(comps) == sorted(
        (m, s) for m in ("inverted_arm", "reach", "all") for s in ("both", "elbow")
    )
    c = comps[("inverted_arm", "both")]
    assert c.deltas["inverted_fraction"] == pytest.approx(
        expected_delta(GOOD, "both", "inverted_arm", 0, 100)
    )
    # wrist +0.45 mm is within the 0.5 mm tolerance; with a tight one it hurts: mixed overall
    assert c.verdicts["wrist_error_mm_median"] == "no clear change"
    strict = compare_settings(runs, "none", {"wrist_error_mm_median": 0.1})
    c = next(x for x in strict if (x.motion, x.setting) == ("inverted_arm", "both"))
    assert c.verdicts["wrist_error_mm_median"] == "hurts"
    assert c.verdict == "mixed"


def test_html_is_self_contained(report: tuple[Path, list[Path]]) -> None:
    runs_dir, paths = report
    page = (runs_dir / "report.html").read_text()
    images = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    pngs = [p for p in paths if p.suffix == ".png"]
    assert len(images) == len(pngs) == 4
    assert {base64.b64decode(i) for i in images} == {p.read_bytes() for p in pngs}
    assert 'src="report/' not in page
    assert page.startswith("<!DOCTYPE html>") and page.rstrip().endswith("</html>")
    assert "<strong>helps</strong>" in page and "<table>" in page


def test_failed_pending_and_missing_metrics_are_listed(report: tuple[Path, list[Path]]) -> None:
    runs_dir, _ = report
    md = (runs_dir / "report.md").read_text()
    failed = table_after(md, "## Failed runs")
    assert [r["run"] for r in failed] == [f"`{FAILED}`"]
    assert failed[0]["error"] == ERROR.replace("|", "\\|")
    assert f"`{PENDING}`" in md.split("## Pending runs")[1]
    assert f"`{NO_METRICS_JSON}`: metrics.json is missing" in md
    assert "12 runs: 10 done, 1 failed, 1 pending — 4 scenes × 3 settings" in md
    assert "Which joint-limit prior stops the inverted arm?" in md
    grid = {r["scene"]: r for r in table_after(md, "# Experiment report: limits_ablation")}
    assert grid["reach_b"]["elbow"] == "failed" and grid["reach_b"]["both"] == "pending"


def test_rebuild_is_identical_and_leaves_no_temp_files(built: tuple[Path, list[Path]]) -> None:
    runs_dir, paths = built
    before = {p: p.read_bytes() for p in paths}
    again = build_report(runs_dir)
    assert again == paths
    assert {p: p.read_bytes() for p in again} == before
    leftovers = [p for p in runs_dir.rglob("*") if p.name.startswith(".") or ".part" in p.name]
    assert leftovers == []


def test_baseline_falls_back_to_the_first_setting(runs_dir: Path) -> None:
    build_report(runs_dir, baseline="no_such_setting", formats=("md",))
    md = (runs_dir / "report.md").read_text()
    assert "The requested baseline `no_such_setting` is not among the settings; using `both`" in md
    assert {s for _m, s in helps_rows(md)} == {"`elbow`", "`none`"}


def test_missing_timings_and_experiment_are_notes(runs_dir: Path) -> None:
    (runs_dir / "timings.csv").unlink()
    (runs_dir / "experiment.yaml").unlink()
    paths = build_report(runs_dir)
    assert runs_dir / "report/speed_by_stage.png" not in paths
    md = (runs_dir / "report.md").read_text()
    assert md.startswith("# Experiment report: RUNS\n")
    assert "timings.csv is missing" in md
    rows = {r["setting"]: r for r in table_after(md, "## Per setting (over all scenes)")}
    assert rows["`none`"]["fit rate (frames/s)"] == "n/a"


def test_stale_figure_is_removed(built: tuple[Path, list[Path]]) -> None:
    runs_dir, _ = built
    assert (runs_dir / "report/speed_by_stage.png").exists()
    (runs_dir / "timings.csv").unlink()
    build_report(runs_dir)
    assert not (runs_dir / "report/speed_by_stage.png").exists()
    assert "speed_by_stage" not in (runs_dir / "report.html").read_text()


def test_missing_summary_is_a_report_error(tmp_path: Path) -> None:
    with pytest.raises(ReportError, match=r"no summary\.csv.*armtrack report") as e:
        build_report(tmp_path)
    assert isinstance(e.value, ValueError)
    assert str(tmp_path) in str(e.value)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("mutate", "needle"),
    [
        (lambda text: "", "empty"),
        (lambda text: text.rsplit("\n", 2)[0] + "\nreach_b__none,reach_b\n", "fields"),
        (lambda text: text.replace("wrist_error_mm_median", "wrist_mm"), "missing"),
        (lambda text: text.replace(",pending,", ",runnning,"), "status"),
        (lambda text: text.replace(",0.5,", ",half,", 1), "expected a number"),
        (lambda text: text + text.splitlines()[1] + "\n", "twice"),
    ],
    ids=["empty", "ragged", "column", "status", "number", "duplicate"],
)
def test_corrupt_summary_is_a_report_error(
    runs_dir: Path, mutate: Callable[[str], str], needle: str
) -> None:
    path = runs_dir / "summary.csv"
    path.write_text(mutate(path.read_text()))
    with pytest.raises(ReportError, match="armtrack report") as e:
        build_report(runs_dir)
    assert needle in str(e.value) and "corrupt" in str(e.value)
    assert not (runs_dir / "report.md").exists()


def test_corrupt_metrics_json_is_tolerated(runs_dir: Path) -> None:
    (runs_dir / "runs" / "ia_a__none" / "metrics.json").write_text("{not json")
    build_report(runs_dir, formats=("md",))
    md = (runs_dir / "report.md").read_text()
    assert "`ia_a__none`: metrics.json is unreadable (JSONDecodeError)" in md


def test_unknown_format_is_rejected(runs_dir: Path) -> None:
    with pytest.raises(ValueError, match="'pdf'"):
        build_report(runs_dir, formats=("md", "pdf"))
    assert build_report(runs_dir, formats=("md",))[0] == runs_dir / "report.md"
    assert not (runs_dir / "report.html").exists()


def test_import_is_light() -> None:
    code = (
        "import sys, armtrack.tracker.experiments.report; "
        "print(sorted(m for m in ('torch', 'open3d', 'matplotlib', 'cv2') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
