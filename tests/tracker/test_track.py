"""Sequence tracking: joint limits fix the twist ambiguity; statuses; the CLI end to end.

The headline test tracks clouds sampled from the true body surface along a motion that makes the
twist unobservable: the elbow straightens fully, the upper arm twists by 105° while it is
straight, then the elbow bends again (the motion of the bundled inverted-arm scene, without
rendering). The same optimiser, data,
initialisation and schedule run with and without the priors.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from armtrack.limits.synth import compose_swing_twist
from armtrack.tracker.fitting.arm_fit import FitConfig
from armtrack.tracker.fitting.body import ArmBody
from armtrack.tracker.fitting.sequence import (
    FramePose,
    synthetic_arm_cloud,
    track_clouds,
    twist_deg,
)

from .test_fit import QUICK_FIT, T_SCENE, VIEWPOINTS, limits_model_path, model_cache_dir  # noqa: F401

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def model_path(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return limits_model_path(model_cache_dir(request, tmp_path_factory))


@pytest.fixture(scope="module")
def model(model_path: Path):  # type: ignore[no-untyped-def]
    from armtrack.limits.model import JointLimitModel

    return JointLimitModel.load(model_path, side="right")


def straight_twist_sequence() -> tuple[np.ndarray, np.ndarray]:
    """Shoulder quaternions (F, 4) and flexions (F,) deg: bend 90→0, twist −40→65 straight, 0→90."""
    flex = np.concatenate([np.linspace(90, 0, 8), np.zeros(8), np.linspace(0, 90, 9)[1:]])
    tw = np.concatenate([np.full(8, -40.0), np.linspace(-40.0, 65.0, 8), np.full(8, 65.0)])
    q = compose_swing_twist(
        torch.full((24,), 75.0, dtype=torch.float64),
        torch.full((24,), 45.0, dtype=torch.float64),
        torch.as_tensor(tw),
    ).numpy()
    return q, flex


def _errors(poses: list[FramePose], q: np.ndarray, flex: np.ndarray, body: ArmBody) -> dict:
    from armtrack.tracker.fitting.kinematics import forward_kinematics

    est_q = np.array([p.shoulder_quaternion_wxyz for p in poses])
    d = twist_deg(est_q) - twist_deg(q)
    tw = np.abs((d + 180) % 360 - 180)
    fl = np.array([p.elbow_flexion_deg for p in poses])
    true = forward_kinematics(
        torch.as_tensor(q), torch.as_tensor(np.radians(flex)), body, torch.as_tensor(T_SCENE)
    )
    wrist = np.linalg.norm(np.array([p.wrist_mm for p in poses]) - true.wrist_mm.numpy(), axis=1)
    elbow = np.linalg.norm(np.array([p.elbow_mm for p in poses]) - true.elbow_mm.numpy(), axis=1)
    return {
        "twist": tw,
        "flex": fl,
        "inverted": (tw > 90) | (fl < 0),
        "wrist": wrist,
        "elbow": elbow,
    }


def test_limits_fix_the_twist_ambiguity(model) -> None:  # type: ignore[no-untyped-def]
    body = ArmBody()
    q, flex = straight_twist_sequence()
    assert bool(model.contains(torch.as_tensor(q)).all()), "the motion must be humanly possible"
    clouds = [
        (i, synthetic_arm_cloud(q[i], flex[i], body, T_SCENE, viewpoints_mm=VIEWPOINTS, seed=i))
        for i in range(len(flex))
    ]
    runs = {}
    for prior in ("both", "none"):
        poses = track_clouds(
            clouds,
            body,
            T_SCENE,
            FitConfig(prior=prior),
            model,
            viewpoints_mm=VIEWPOINTS,
            truth_init=(q[0], flex[0]),
        )
        assert all(p.status in ("converged", "max_iter") for p in poses)
        runs[prior] = _errors(poses, q, flex, body)
    lim, free = runs["both"], runs["none"]
    flexed = flex >= 30
    assert not lim["inverted"].any(), (
        f"with limits, inverted frames {np.flatnonzero(lim['inverted']).tolist()} "
        f"(twist errors {lim['twist'].round(0).tolist()})"
    )
    assert np.median(lim["wrist"]) < 20.0 and np.median(lim["elbow"]) < 15.0
    assert np.median(lim["twist"][flexed]) < 10.0
    assert (lim["flex"] >= 0).all()
    # without limits, whichever branch the fit takes explains the points: its joints are where
    # the true ones are (the ambiguity is in the twist, not the data); whether it inverts is
    # measured by the prior study (benchmarks/prior_study_report.py), never asserted here
    assert np.median(free["wrist"]) < 20.0


def test_no_data_frames_carry_the_previous_pose(model) -> None:  # type: ignore[no-untyped-def]
    body = ArmBody()
    q, flex = straight_twist_sequence()
    cloud0 = synthetic_arm_cloud(q[0], flex[0], body, T_SCENE, seed=0)
    empty = np.zeros((0, 3))
    tiny = cloud0[:5]
    seq = [(0, empty), (1, cloud0), (2, empty), (3, tiny), (4, cloud0)]
    poses = track_clouds(seq, body, T_SCENE, FitConfig(init="search"), model)
    assert [p.status for p in poses][:4] == ["no_data", "converged", "no_data", "no_data"]
    assert math.isnan(poses[0].elbow_flexion_deg) and poses[0].init == "none"
    assert poses[1].init == "search"
    assert poses[2].shoulder_quaternion_wxyz == poses[1].shoulder_quaternion_wxyz
    assert poses[3].elbow_mm == poses[1].elbow_mm and poses[3].n_points < 60
    assert poses[4].status in ("converged", "max_iter") and poses[4].init == "warm"
    # a first frame without data reports no pose, even when the truth would initialise it
    poses = track_clouds(seq[:2], body, T_SCENE, FitConfig(), model, truth_init=(q[0], flex[0]))
    assert poses[0].status == "no_data" and math.isnan(poses[0].elbow_flexion_deg)
    assert poses[1].init == "warm" and poses[1].status in ("converged", "max_iter")


def test_divergence_reinitialises_by_search(model) -> None:  # type: ignore[no-untyped-def]
    body = ArmBody()
    q, flex = straight_twist_sequence()
    good = synthetic_arm_cloud(q[0], flex[0], body, T_SCENE, seed=0)
    # a frame whose arm points lie far from the warm start (the arm raised the other way)
    other_q = compose_swing_twist(torch.tensor(30.0), torch.tensor(-90.0), torch.tensor(0.0))
    jump = synthetic_arm_cloud(other_q.numpy(), 20.0, body, T_SCENE, seed=1)
    cfg = FitConfig(prior="none", crop_margin_mm=400.0, max_iter=2, diverged_data_cost=0.3)
    poses = track_clouds(
        [(0, good), (1, jump), (2, jump)], body, T_SCENE, cfg, model, truth_init=(q[0], flex[0])
    )
    assert poses[0].init == "truth"
    assert poses[1].status == "diverged"
    assert poses[2].init == "search"


def test_track_cli_on_a_slice_of_the_inverted_arm_scene(model_path: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from armtrack.cli import app

    out = tmp_path / "run"
    res = CliRunner().invoke(
        app,
        [
            "track",
            str(REPO / "sample_scenes" / "inverted_arm"),
            "--limits",
            str(model_path),
            "-o",
            str(out),
            "--frames",
            "0:4",
            "--set",
            "overlay_frames=[3]",
        ],
    )
    assert res.exit_code == 0, res.output
    poses = json.loads((out / "poses.json").read_text())
    assert [f["frame"] for f in poses["frames"]] == [0, 1, 2, 3]
    rec = poses["frames"][3]
    for key in (
        "shoulder_quaternion_wxyz",
        "elbow_flexion_deg",
        "shoulder_mm",
        "elbow_mm",
        "wrist_mm",
        "cost",
        "limit_field",
        "iterations",
        "status",
    ):
        assert key in rec
    assert rec["limit_field"] >= 1.0
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == 4 and m["inverted_fraction"] == 0.0
    assert m["wrist_error_mm_median"] < 20 and m["elbow_error_mm_median"] < 15
    assert m["twist_error_deg_median"] < 10
    for name in (
        "track_config.yaml",
        "overlay_000003.png",
        "view3d.png",
        "errors.png",
        "clouds/000000.ply",
    ):
        assert (out / name).is_file(), name
    # the cached clouds are reused, --no-limits writes the same files
    res = CliRunner().invoke(
        app,
        [
            "track",
            str(REPO / "sample_scenes" / "inverted_arm"),
            "--no-limits",
            "-o",
            str(out),
            "--frames",
            "0:2",
            "--set",
            "figures=false",
        ],
    )
    assert res.exit_code == 0, res.output
    assert json.loads((out / "poses.json").read_text())["prior"] == "none"


def test_track_cli_refuses_both_or_neither(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from armtrack.cli import app

    res = CliRunner().invoke(app, ["track", "-o", str(tmp_path)])
    assert res.exit_code == 2 and "exactly one" in res.output
    res = CliRunner().invoke(app, ["track", "--no-limits", "--prior", "both", "-o", str(tmp_path)])
    assert res.exit_code == 2


def test_scene_without_truth_skips_metrics(tmp_path: Path) -> None:
    import shutil

    from typer.testing import CliRunner

    from armtrack.cli import app

    src = REPO / "sample_scenes" / "inverted_arm"
    scene = tmp_path / "scene"
    for cam in ("cam0", "cam1", "cam2", "cam3"):
        (scene / "images" / cam).mkdir(parents=True)
        for f in (0, 1):
            shutil.copy(src / "images" / cam / f"{f:06d}.png", scene / "images" / cam)
    shutil.copy(src / "calibration.yaml", scene)
    shutil.copy(src / "scene.yaml", scene)  # the body and the torso's placement
    out = tmp_path / "out"
    res = CliRunner().invoke(
        app, ["track", str(scene), "--no-limits", "-o", str(out), "--set", "figures=false"]
    )
    assert res.exit_code == 0, res.output
    assert not (out / "metrics.json").exists()
    frames = json.loads((out / "poses.json").read_text())["frames"]
    assert [f["init"] for f in frames] == ["search", "warm"]
    assert all(f["status"] in ("converged", "max_iter") for f in frames)


def test_a_failing_fit_does_not_stop_the_sequence(model, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    import armtrack.tracker.fitting.sequence as T

    body = ArmBody()
    q, flex = straight_twist_sequence()
    cloud = synthetic_arm_cloud(q[0], flex[0], body, T_SCENE, seed=0)
    real = T._fit_warm
    calls = {"n": 0}

    def flaky(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 2:  # frame 1
            raise RuntimeError("linalg.solve: singular")
        return real(*args, **kwargs)

    monkeypatch.setattr(T, "_fit_warm", flaky)
    seq = [(0, cloud), (1, cloud), (2, cloud)]
    poses = track_clouds(seq, body, T_SCENE, FitConfig(), model, truth_init=(q[0], flex[0]))
    assert [p.status for p in poses][1] == "diverged"
    assert poses[2].init == "search" and poses[2].status in ("converged", "max_iter")


def test_demo_tracking_part_writes_the_comparison(model_path: Path, tmp_path: Path) -> None:
    from armtrack.tracker.stages import run_track_demo

    res = run_track_demo(tmp_path, model_path, quick=True)
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert set(m) == {"with_limits", "without_limits"}
    for key in (
        "frames",
        "inverted_fraction",
        "twist_error_deg_median",
        "twist_error_deg_p95",
        "elbow_error_mm_median",
        "wrist_error_mm_median",
        "fit_fps",
    ):
        assert key in m["with_limits"] and key in m["without_limits"], key
    assert m["with_limits"]["inverted_fraction"] == 0.0
    assert (
        json.loads((tmp_path / "track" / "without_limits" / "poses.json").read_text())["prior"]
        == "none"
    )
    # both runs read the clouds of one stereo pass made before them (no stereo in their times)
    assert len(list((tmp_path / "track" / "clouds").glob("*.ply"))) == m["with_limits"]["frames"]
    assert m["with_limits"]["stereo_time_s"] == m["without_limits"]["stereo_time_s"] == 0.0
    for name in (
        "track_config.yaml",
        "track/comparison.png",
        "track/errors.png",
        "track/with_limits/track_config.yaml",
        "track/without_limits/track_config.yaml",
    ):
        assert (tmp_path / name).is_file(), name
    assert res["seconds"]["track"] > 0


def test_shoulder_clamp_projects_a_fit_that_ends_outside(model) -> None:  # type: ignore[no-untyped-def]
    """The data say 'twisted beyond the limit': without the shoulder clamp the (weight-1) prior
    lets the fit stay outside; with it the frame's shoulder is projected into the valid set."""
    body = ArmBody()
    q = compose_swing_twist(
        torch.tensor(60.0, dtype=torch.float64),
        torch.tensor(60.0, dtype=torch.float64),
        torch.tensor(150.0, dtype=torch.float64),
    )
    assert not bool(model.contains(q))
    seq = [(i, synthetic_arm_cloud(q.numpy(), 80.0, body, T_SCENE, seed=i)) for i in range(2)]
    init = (q.numpy(), 80.0)
    free = track_clouds(seq, body, T_SCENE, FitConfig(), model, truth_init=init)
    clamped = track_clouds(
        seq, body, T_SCENE, FitConfig(clamp_shoulder=True), model, truth_init=init
    )
    assert free[-1].limit_field < 1.0  # left outside: the prior alone is a soft penalty
    assert all(p.limit_field >= 1.0 for p in clamped)  # projected inside after every frame
    est = np.array([p.shoulder_quaternion_wxyz for p in clamped])
    assert bool(model.contains(torch.as_tensor(est)).all())


def test_twisted_starts_outside_the_limits_are_turned_back(model, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Near a straight elbow the extra twist starts are tried, but never outside the range."""
    import armtrack.tracker.fitting.sequence as track_mod
    from armtrack.tracker.fitting.arm_fit import ArmObjective

    q, flex = straight_twist_sequence()
    body = ArmBody()
    i = int(np.argmin(flex))  # the straight phase
    seen: dict[str, torch.Tensor] = {}
    real = track_mod.fit_arm

    def spy(obj, q0, b0, **kw):  # type: ignore[no-untyped-def]
        seen[obj.cfg.prior] = q0.clone()
        return real(obj, q0, b0, **kw)

    monkeypatch.setattr(track_mod, "fit_arm", spy)
    pts = torch.as_tensor(synthetic_arm_cloud(q[i], flex[i], body, T_SCENE, seed=0))
    qt = torch.as_tensor(q[i], dtype=torch.float64)
    bt = torch.tensor(math.radians(float(flex[i])), dtype=torch.float64)
    fractions = (1.0, 0.75, 0.5, 0.25)
    for prior, fr in (("none", fractions), ("both", fractions), ("shoulder", (1.0,))):
        cfg = FitConfig(prior=prior, straight_twist_fractions=fr)
        obj = ArmObjective(pts, body, torch.as_tensor(T_SCENE), cfg, model)
        track_mod._fit_warm(obj, qt, bt, cfg)
    free, lim, dropped = seen["none"], seen["both"], seen["shoulder"]

    def turn(s: torch.Tensor) -> float:  # twist of a start relative to the warm start, degrees
        return float((twist_deg(s) - twist_deg(qt) + 180.0) % 360.0 - 180.0)

    assert free.shape[0] == 3  # the warm start and both full twists
    assert sorted(round(turn(s)) for s in free[1:]) == [-90, 90]
    assert bool(model.contains(lim).all()), "every start with the prior is inside the range"
    assert not bool(model.contains(free[1:]).all()), "a full twist should leave the range here"
    assert lim.shape[0] < 3 or not torch.allclose(lim, free)
    for s in lim[1:]:
        t = abs(turn(s))
        assert any(abs(t - 90.0 * f) < 0.5 for f in fractions), t
    # with the full twist only, the starts outside are dropped and the others kept as they are
    keep = model.contains(free[1:])
    assert dropped.shape[0] == 1 + int(keep.sum())
    assert torch.allclose(dropped[1:], free[1:][keep])
