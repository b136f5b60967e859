"""The tracking stages (armtrack.tracker.stages) and the CLI around them: wrong-frame models,
one-line errors, nothing left behind by a failed run (issue 16 items 1, 2, 4, 10, 11, 12)."""

from __future__ import annotations

import json
import os
import shutil
import socket
from pathlib import Path

import pytest
from typer.testing import CliRunner

from armtrack.cli import app
from armtrack.errors import InputError

from .test_fit import limits_model_path, model_cache_dir

REPO = Path(__file__).resolve().parents[2]
SCENE = REPO / "sample_scenes" / "inverted_arm"


@pytest.fixture(scope="module")
def model_path(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return limits_model_path(model_cache_dir(request, tmp_path_factory))


def _model_file(src: Path, dest: Path, **changes: str) -> Path:
    doc = json.loads(src.read_text(encoding="utf-8"))
    doc.update(changes)
    dest.write_text(json.dumps(doc), encoding="utf-8")
    return dest


def _small_scene(dest: Path, frames: int = 2, size: tuple[int, int] | None = None) -> Path:
    """The first frames of the bundled scene (images, calibration, truth), optionally with the
    calibration's image size changed."""
    dest.mkdir()
    calib = (SCENE / "calibration.yaml").read_text(encoding="utf-8")
    if size is not None:
        for cam in ("cam0", "cam1", "cam2", "cam3"):
            calib = calib.replace(f"width_{cam}: 640", f"width_{cam}: {size[0]}")
            calib = calib.replace(f"height_{cam}: 480", f"height_{cam}: {size[1]}")
    (dest / "calibration.yaml").write_text(calib, encoding="utf-8")
    for cam_dir in (SCENE / "images").iterdir():
        (dest / "images" / cam_dir.name).mkdir(parents=True)
        for f in range(frames):
            shutil.copy(cam_dir / f"{f:06d}.png", dest / "images" / cam_dir.name)
    return dest


def _error_line(res) -> str:  # type: ignore[no-untyped-def]
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), res.output
    return lines[0]


def _nothing_under(folder: Path, name: str) -> None:
    left = [p.name for p in folder.iterdir() if p.name == name or ".partial" in p.name]
    assert not left, f"left behind: {left}"


# ------------------------------------------------------------------ item 1: wrong-frame models
@pytest.mark.parametrize(
    ("changes", "needles"),
    [
        ({"reference": "lab"}, ("lab reference frame", "ISB thorax frame", "IJ, PX, C7, T8")),
        ({"side": "left"}, ("left-side model", "--side right")),
        ({"joint": "hip"}, ("hip joint", "shoulder model")),
        ({"joint": "elbow"}, ("joint must be one of shoulder, hip",)),
    ],
)
def test_track_refuses_a_model_that_does_not_fit(model_path, tmp_path, changes, needles) -> None:  # type: ignore[no-untyped-def]
    bad = _model_file(model_path, tmp_path / "bad.json", **changes)
    out = tmp_path / "out"
    res = CliRunner().invoke(
        app, ["track", str(SCENE), "--limits", str(bad), "--frames", "0:1", "-o", str(out)]
    )
    assert res.exit_code == 2
    line = _error_line(res)
    assert str(bad) in line and all(n in line for n in needles), line
    _nothing_under(tmp_path, "out")


def test_stages_refuse_a_lab_frame_model_everywhere(model_path, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from armtrack.tracker import stages
    from armtrack.tracker.fitting.body import ArmBody

    lab_path = _model_file(model_path, tmp_path / "lab.json", reference="lab")
    with pytest.raises(stages.ModelMismatchError, match="lab reference frame"):
        stages.load_limits_model(lab_path)  # what batch planning calls
    from armtrack.limits.model import JointLimitModel

    lab = JointLimitModel.load(lab_path)
    cfg = stages.track_config()
    with pytest.raises(stages.ModelMismatchError):
        stages.make_tracker(ArmBody(), cfg.fit, lab)  # what service sessions call
    with pytest.raises(stages.ModelMismatchError):
        stages.track_scene(SCENE, tmp_path / "out", cfg, lab, frames=[0])
    assert not (tmp_path / "out").exists()
    assert stages.load_limits_model(model_path).reference == "isb"


def test_limits_file_not_found_says_so(tmp_path: Path) -> None:
    res = CliRunner().invoke(
        app, ["track", str(SCENE), "--limits", "nope.json", "-o", str(tmp_path / "o")]
    )
    assert res.exit_code == 2 and "nope.json: limits model file not found" in _error_line(res)
    res = CliRunner().invoke(app, ["serve", "--limits", "nope.json"])
    line = _error_line(res)
    assert res.exit_code == 2 and "--limits nope.json: model file not found" in line, line
    assert "nope=" not in line


# ------------------------------------------------------------------ item 4 / 12: leftovers
def test_track_with_wrong_image_sizes_is_one_line_and_creates_nothing(tmp_path: Path) -> None:
    scene = _small_scene(tmp_path / "scene", size=(320, 240))
    res = CliRunner().invoke(app, ["track", str(scene), "--no-limits", "-o", str(tmp_path / "out")])
    assert res.exit_code == 2
    line = _error_line(res)
    assert "640x480" in line and "320x240" in line and "calibration.yaml" in line, line
    _nothing_under(tmp_path, "out")


def test_stereo_with_wrong_image_sizes_leaves_nothing(tmp_path: Path) -> None:
    scene = _small_scene(tmp_path / "scene", size=(320, 240))
    res = CliRunner().invoke(app, ["stereo", str(scene), "-o", str(tmp_path / "clouds")])
    assert res.exit_code == 2 and "320x240" in _error_line(res)
    _nothing_under(tmp_path, "clouds")


def test_stereo_where_every_frame_fails_writes_no_config_or_quality(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from armtrack.tracker.sensing import pointcloud
    from armtrack.tracker.sensing.stereo import StereoError

    def boom(*args: object, **kwargs: object) -> None:
        raise StereoError("pair cam0-cam1: no match")

    monkeypatch.setattr(pointcloud, "frame_point_cloud", boom)
    scene = _small_scene(tmp_path / "scene")
    res = CliRunner().invoke(app, ["stereo", str(scene), "-o", str(tmp_path / "clouds")])
    assert res.exit_code == 1 and "failed frame 0: pair cam0-cam1" in res.output, res.output
    _nothing_under(tmp_path, "clouds")


def test_a_track_run_that_fails_late_leaves_no_output(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from armtrack.tracker import stages
    from armtrack.tracker.fitting import figures

    def boom(*args: object, **kwargs: object) -> None:
        raise RuntimeError("disk full")

    monkeypatch.setattr(figures, "write_track_figures", boom)
    scene = _small_scene(tmp_path / "scene", frames=1)
    cfg = stages.track_config(None, ["fit.max_iter=2"], prior="none")
    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match="disk full"):
        stages.track_scene(scene, out, cfg, None)
    _nothing_under(tmp_path, "out")
    # an existing output folder keeps what it had
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(RuntimeError):
        stages.track_scene(scene, out, cfg, None)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    assert not [p for p in tmp_path.iterdir() if ".partial" in p.name]


def test_track_refuses_missing_clouds_before_writing(tmp_path: Path) -> None:
    from armtrack.tracker import stages

    cfg = stages.track_config(None, prior="none")
    (tmp_path / "clouds").mkdir()
    with pytest.raises(InputError, match="cloud not found"):
        stages.track_scene(SCENE, tmp_path / "out", cfg, clouds_dir=tmp_path / "clouds", frames=[0])
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------ item 2: --threads
@pytest.mark.parametrize("command", ["track", "render", "stereo", "demo"])
def test_commands_take_threads(command: str) -> None:
    res = CliRunner().invoke(app, [command, "--help"], terminal_width=200)
    assert res.exit_code == 0 and "--threads" in res.output


def test_threads_are_applied(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import torch

    from armtrack.threads import THREAD_ENV

    for k in THREAD_ENV:
        monkeypatch.setenv(k, os.environ.get(k, ""))
    before = torch.get_num_threads()
    try:
        scene = _small_scene(tmp_path / "scene", frames=1, size=(320, 240))
        res = CliRunner().invoke(app, ["stereo", str(scene), "--threads", "1"])
        assert res.exit_code == 2  # the sizes differ, but the threads were set first
        assert torch.get_num_threads() == 1 and os.environ["OMP_NUM_THREADS"] == "1"
    finally:
        torch.set_num_threads(before)


# ------------------------------------------------------------------ items 10 and 11
def test_report_with_an_unknown_baseline(tmp_path: Path) -> None:
    tasks = [
        {"kind": "track", "id": f"s__{n}", "out": f"runs/s__{n}", "deps": [], "spec": {},
         "label": {"setting": n}}
        for n in ("both", "none")
    ]  # fmt: skip
    plan = {"format": "armtrack-batch-plan", "tasks": tasks, "override_keys": []}
    (tmp_path / "plan.json").write_text(json.dumps(plan))
    res = CliRunner().invoke(app, ["report", str(tmp_path), "--baseline", "nosuch"])
    assert res.exit_code == 2
    line = _error_line(res)
    assert "'nosuch'" in line and "both, none" in line, line
    assert not (tmp_path / "summary.csv").exists()


def test_serve_on_a_busy_port_is_one_line_before_the_ready_line() -> None:
    from armtrack.tracker.cli.serve import check_port

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(InputError, match="cannot listen"):
            check_port("127.0.0.1", port)
        res = CliRunner().invoke(app, ["serve", "--port", str(port)])
    assert res.exit_code == 2
    line = _error_line(res)
    assert f"--port {port}" in line and "armtrack serve:" not in res.output
    check_port("127.0.0.1", 0)
