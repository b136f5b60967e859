"""The upper-body tracking stage end to end on a few rendered frames: outputs, truth never read
to fit, a camera missing in a frame, bad input, the with/without comparison and the CLI.

One module-scoped render (three frames of ``sample_scenes/upper_inverted_arm``, no depth) is
shared; the runs use a short calibration and a small search so that the file takes well under a
minute of fitting.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from armtrack.errors import InputError
from armtrack.limits import JointLimitModel
from armtrack.limits.synth import SyntheticSubject
from armtrack.resources import default_path
from armtrack.tracker.stages.upper_track import (
    UPPER_POSES_FORMAT,
    compare_upper_with_without_limits,
    load_upper_run_config,
    track_upper_scene,
)

FRAMES = [0, 1, 2]
QUICK = [
    "calibration.frames=2",
    "calibration.stride=1",
    "calibration.rounds=1",
    "calibration.lbfgs_iter=10",
    "track.search_keep=2",
]


@pytest.fixture(scope="module")
def model() -> JointLimitModel:
    """A quick right-shoulder model of the default synthetic subject (seconds)."""
    q = SyntheticSubject().sample_valid(3000, torch.Generator().manual_seed(0))
    return JointLimitModel.fit(q, {"guided": {"steps": 60, "refine_rounds": 0}})


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Frames 0-2 of the upper-body inverted arm, rendered (images, calibration, truth)."""
    from armtrack.tracker.stages.scenes import render_scene_file

    out = tmp_path_factory.mktemp("upper") / "scene"
    render_scene_file(
        default_path("sample_scenes/upper_inverted_arm/scene.yaml"), out, frames=FRAMES, depth=False
    )
    return out


@pytest.fixture(scope="module")
def run(scene: Path, model: JointLimitModel, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    out = tmp_path_factory.mktemp("run") / "track"
    return track_upper_scene(scene, out, load_upper_run_config(None, QUICK), model, limits_path="m")


def _frames(path: Path) -> list[dict]:
    """The per-frame records of ``poses.json`` without their wall times."""
    frames = json.loads((path / "poses.json").read_text())["frames"]
    return [{k: v for k, v in f.items() if k != "fit_time_s"} for f in frames]


def test_outputs_and_metrics(run) -> None:  # type: ignore[no-untyped-def]
    """Every file is written, the poses are those of the returned run, and the fit is close."""
    out = run.out_dir
    for name in ("poses.json", "sizes.json", "metrics.json", "track_config.yaml", "overlay.png"):
        assert (out / name).is_file(), name
    doc = json.loads((out / "poses.json").read_text())
    assert doc["format"] == UPPER_POSES_FORMAT and doc["use_limits"] is True
    assert [f["frame"] for f in doc["frames"]] == FRAMES
    assert doc["frames"] == [p.to_dict() for p in run.poses]
    assert sorted(doc["frames"][0]["joints_mm"]) == sorted(
        [
            "right_shoulder",
            "right_elbow",
            "right_wrist",
            "left_shoulder",
            "left_elbow",
            "left_wrist",
        ]
    )
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == 3 and m["status"] == {"ok": 3}
    assert m["mpjpe_mm"]["mean"] < 40.0
    assert m["thorax_position_mm"]["median"] < 40.0
    assert m["half_turn"]["count"] == 0 and m["backwards_elbow"]["count"] == 0
    assert set(m["sizes"]["percent"]) >= {"upper_arm_length_mm", "forearm_length_mm"}
    sizes = json.loads((out / "sizes.json").read_text())
    assert sizes["calibration"]["frames"] == [0, 1]
    assert not list(out.parent.glob(".*partial*"))


def test_truth_is_never_read_to_fit(
    scene: Path, model: JointLimitModel, run, tmp_path: Path
) -> None:  # type: ignore[no-untyped-def]
    """The same folder without truth.json gives identical poses (and no metrics)."""
    blind = tmp_path / "blind"
    shutil.copytree(scene, blind)
    (blind / "truth.json").unlink()
    other = track_upper_scene(blind, tmp_path / "out", load_upper_run_config(None, QUICK), model)
    assert other.metrics is None and not (tmp_path / "out" / "metrics.json").exists()
    assert _frames(tmp_path / "out") == _frames(run.out_dir)


def test_a_camera_missing_in_one_frame_is_tracked_without_it(
    scene: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Frame 1 without cam2 and cam3: tracked from the other pair, flagged in the log."""
    from armtrack.tracker.fitting.upper_body import UpperBodySizes

    part = tmp_path / "part"
    shutil.copytree(scene, part)
    for cam in ("cam2", "cam3"):
        (part / "images" / cam / "000001.png").unlink()
    cfg = load_upper_run_config(None, [*QUICK, "track.fit.use_limits=false", "figures=false"])
    with caplog.at_level("WARNING"):
        r = track_upper_scene(part, tmp_path / "out", cfg, None, frames=[1], sizes=UpperBodySizes())
    assert [p.status for p in r.poses] == ["ok"]
    assert "tracked with pairs" in caplog.text
    assert r.metrics is not None and r.metrics["mpjpe_mm"]["mean"] < 60.0


def test_bad_input(scene: Path, model: JointLimitModel, tmp_path: Path) -> None:
    """Clear errors, nothing written: no model with limits on, a left or hip model, no
    calibration, images of the wrong size."""
    cfg = load_upper_run_config(None, QUICK)
    out = tmp_path / "out"
    with pytest.raises(InputError, match="--no-limits"):
        track_upper_scene(scene, out, cfg, None)
    left = JointLimitModel(model.blobs, model.chart, side="left")
    with pytest.raises(InputError, match="right"):
        track_upper_scene(scene, out, cfg, left)
    hip = JointLimitModel(model.blobs, model.chart, joint="hip")
    with pytest.raises(InputError, match=r"hip|shoulder"):
        track_upper_scene(scene, out, cfg, hip)
    nocal = tmp_path / "nocal"
    shutil.copytree(scene, nocal)
    (nocal / "calibration.yaml").unlink()
    with pytest.raises(InputError, match="calibration"):
        track_upper_scene(nocal, out, cfg, model)
    small = tmp_path / "small"
    shutil.copytree(scene, small)
    import cv2

    p = small / "images" / "cam0" / "000000.png"
    cv2.imwrite(str(p), cv2.resize(cv2.imread(str(p)), (320, 240)))
    with pytest.raises(InputError, match="320x240"):
        track_upper_scene(small, out, cfg, model)
    assert not out.exists()


def test_compare_with_without_limits(scene: Path, model: JointLimitModel, tmp_path: Path) -> None:
    """Both runs share the clouds and differ only in the priors; both folders and the figure."""
    cfg = load_upper_run_config(None, QUICK)
    res = compare_upper_with_without_limits(scene, tmp_path / "cmp", model, cfg, frames=[0, 1])
    out = tmp_path / "cmp"
    assert set(res["metrics"]) == {"with_limits", "without_limits"}
    assert (out / "comparison.png").is_file() and (out / "clouds" / "000001.ply").is_file()
    import yaml

    on, off = (
        yaml.safe_load((out / k / "track_config.yaml").read_text())
        for k in ("with_limits", "without_limits")
    )
    assert on["track"]["fit"].pop("use_limits") is True
    assert off["track"]["fit"].pop("use_limits") is False
    assert on == off
    a = json.loads((out / "with_limits" / "poses.json").read_text())
    b = json.loads((out / "without_limits" / "poses.json").read_text())
    assert a["use_limits"] is True and b["use_limits"] is False
    # the priors are the only difference: with them off the prior terms are exact zeros
    assert all(f["terms"]["shoulder"] == 0.0 for f in b["frames"])
    assert np.isfinite([f["limit_field"][0] for f in b["frames"]]).all()


def test_cli_track_upper(scene: Path, tmp_path: Path) -> None:
    """``armtrack track DIR --no-limits`` picks the upper body for an upper-body folder."""
    from typer.testing import CliRunner

    from armtrack.cli import app

    args = ["track", str(scene), "--no-limits", "-o", str(tmp_path / "o"), "--frames", "0:2"]
    for s in [*QUICK, "figures=false"]:
        args += ["--set", s]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "statuses" in r.output and "half-turn" in r.output
    assert json.loads((tmp_path / "o" / "poses.json").read_text())["use_limits"] is False
    bad = CliRunner().invoke(app, [*args[:3], "--no-limits", "--prior", "elbow"])
    assert bad.exit_code != 0 and "--prior" in bad.output


def test_upper_experiment_plans_body_clouds_and_both_settings() -> None:
    """``body: upper`` experiments: upper-body scene files render, clouds are body clouds (the
    background removal in their identity), runs differ only in the priors' switch."""
    from armtrack.tracker.experiments.experiment import load_experiment, plan_experiment

    path = default_path("configs/experiments/upper_limits.yaml")
    plan = plan_experiment(load_experiment(path), path)
    kinds = [t.kind for t in plan.tasks]
    assert kinds.count("render") == 8 and kinds.count("clouds") == 8 and len(plan.runs) == 16
    clouds = [t for t in plan.tasks if t.kind == "clouds"]
    assert all(t.spec["body"] == "upper" and "segment" in t.spec["stereo"] for t in clouds)
    renders = [t for t in plan.tasks if t.kind == "render"]
    assert all(t.spec["scene"]["kind"] == "upper_body" for t in renders)
    uses = sorted(t.spec["track"]["track"]["fit"]["use_limits"] for t in plan.runs)
    assert uses == [False] * 8 + [True] * 8
    assert all(t.spec["body"] == "upper" for t in plan.runs)
    # every run gets the model, with limits or not: the scene's shared size calibration uses it
    assert all(t.spec["limits_model"] is not None for t in plan.runs)


def test_summary_values_flatten_upper_metrics() -> None:
    """The summary's upper-body columns come from the metrics dict, ``None`` where absent."""
    from armtrack.tracker.experiments.report_data import UPPER_METRIC_COLUMNS, summary_values

    m = {
        "half_turn": {"rate": 0.25},
        "backwards_elbow": {"rate": None},
        "mpjpe_mm": {"mean": 9.5},
        "arms": {"right": {"twist_deg": {"median": 2.0}}, "left": {}},
        "sizes": {"max_abs_percent": 4.0},
    }
    v = summary_values(m)
    assert tuple(v) == UPPER_METRIC_COLUMNS
    assert v["half_turn_rate"] == 0.25 and v["backwards_elbow_rate"] is None
    assert v["mpjpe_mm_mean"] == 9.5 and v["right_twist_deg_median"] == 2.0
    assert v["left_twist_deg_median"] is None and v["thorax_position_mm_median"] is None


def test_priors_and_shared_sizes(scene: Path, model: JointLimitModel, run, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """``prior`` picks the shoulder prior (a baseline fitted on the model's ROM quaternions, or
    none with the ranges kept); ``sizes_cache`` calibrates once and serves every setting."""
    from armtrack.errors import InputError

    rom = SyntheticSubject().sample_valid(3000, torch.Generator().manual_seed(0))
    clouds = run.out_dir / "clouds"
    cache = tmp_path / "calibrations" / "scene.json"
    runs = {}
    for kind in ("box", "none"):
        cfg = load_upper_run_config(None, [*QUICK, f"prior={kind}", "figures=false"])
        runs[kind] = track_upper_scene(
            scene, tmp_path / kind, cfg, model, clouds_dir=clouds, prior_quaternions=rom,
            sizes_cache=cache,
        )  # fmt: skip
        doc = json.loads((tmp_path / kind / "poses.json").read_text())
        assert doc["prior"] == kind
        assert all(f["limit_field"] == [None, None] for f in doc["frames"])  # no learned field
    assert runs["box"].calibration is not None and runs["none"].calibration is None  # read back
    assert runs["box"].sizes == runs["none"].sizes
    assert json.loads(cache.read_text())["format"] == "armtrack-shared-sizes"
    # "none" keeps the elbow and pronation ranges, drops the shoulder term
    assert all(f["terms"]["shoulder"] == 0.0 for f in json.loads(
        (tmp_path / "none" / "poses.json").read_text())["frames"])  # fmt: skip
    with pytest.raises(InputError, match="range-of-motion quaternions"):
        track_upper_scene(
            scene, tmp_path / "bad", load_upper_run_config(None, [*QUICK, "prior=cone"]), model,
            clouds_dir=clouds,
        )  # fmt: skip
    assert not (tmp_path / "bad").exists()


def test_cloud_pipeline_worker_process_gives_the_same_clouds(scene: Path) -> None:
    """Clouds made by the worker process equal those made in-process, in frame order."""
    from armtrack.tracker.stages.body_clouds import CloudPipeline, body_clouds
    from armtrack.tracker.synthetic.scene_dir import SceneDir

    sd = SceneDir(scene)
    cfg = load_upper_run_config()
    ref, _ = body_clouds(sd, sd.rig(), FRAMES, cfg)
    pipe = CloudPipeline(sd, sd.rig(), cfg, None, None, workers=1)
    try:
        pipe.start(FRAMES[:1])
        first = pipe.take(1)
        pipe.start(FRAMES[1:])
        got = first + list(pipe)
    finally:
        pipe.close()
    assert [f for f, _ in got] == FRAMES
    for (_, a), (_, b) in zip(got, ref, strict=True):
        assert np.array_equal(a, b)
    assert pipe.secs["stereo_s"] > 0
