"""Cameras, rigs and calibration files: projection against OpenCV and kornia, round trips, errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from armtrack.config import ConfigError
from armtrack.tracker.sensing import cameras as cams_mod
from armtrack.tracker.sensing.cameras import (
    CalibrationError,
    Camera,
    Rig,
    load_rig,
    read_calibration,
    write_calibration,
)

REPO = Path(__file__).resolve().parents[2]
TINY = REPO / "configs" / "rigs" / "tiny.yaml"
DEFAULT = REPO / "configs" / "rigs" / "default.yaml"


def _distorted_camera() -> Camera:
    K = np.array([[510.0, 0.0, 161.3], [0.0, 505.0, 118.2], [0.0, 0.0, 1.0]])
    dist = np.array([-0.12, 0.05, 0.001, -0.0015, -0.01])
    return Camera("d", K, dist, cams_mod.look_at_pose((300, 2100, 250), (50, 0, -100)), 320, 240)


def _points(seed: int = 0, n: int = 200) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform([-400, -400, -500], [500, 400, 300], size=(n, 3))


def test_public_names() -> None:
    for name in (
        "Camera",
        "Rig",
        "load_rig",
        "read_calibration",
        "write_calibration",
        "CalibrationError",
    ):
        assert name in cams_mod.__all__


def test_convention_camera_frame_opencv() -> None:
    """x right, y down, z forward: a point above the target projects above the image centre."""
    cam = Camera.look_at("c", (0, 2000, 0), (0, 0, 0), fx=500.0, width=160, height=120)
    uv, depth = cam.project(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 100.0], [100.0, 0.0, 0.0]]))
    np.testing.assert_allclose(depth[0], 2000.0)
    assert uv[1, 1] < uv[0, 1]  # up in the world is up in the image (smaller v)
    # Looking along -Y with Z up, world +X is on the image's left.
    assert uv[2, 0] < uv[0, 0]
    R = cam.T_world_cam[:3, :3]
    np.testing.assert_allclose(R @ [0, 0, 1], [0, -1, 0], atol=1e-12)


def test_project_matches_opencv_with_distortion() -> None:
    cam = _distorted_camera()
    P = _points()
    uv, depth = cam.project(P)
    T = cam.T_cam_world
    ref, _ = cv2.projectPoints(P, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], cam.K, cam.dist)
    err = np.abs(uv - ref.reshape(-1, 2))
    assert err.max() < 1e-6, f"worst |Δuv| {err.max():.3g} px at point {int(err.max(1).argmax())}"
    np.testing.assert_allclose(depth, (P @ T[:3, :3].T + T[:3, 3])[:, 2])


def test_project_matches_kornia_pinhole_without_distortion() -> None:
    from kornia.geometry.camera import PinholeCamera

    cam = Camera.look_at(
        "k", (500, 1800, 300), (0, 0, 0), fx=400.0, fy=420.0, width=320, height=240
    )
    P = torch.tensor(_points(1), dtype=torch.float64)
    uv, depth = cam.project(P)
    K4 = torch.eye(4, dtype=torch.float64)
    K4[:3, :3] = torch.tensor(cam.K)
    E = torch.tensor(cam.T_cam_world)
    pin = PinholeCamera(K4[None], E[None], torch.tensor([240.0]), torch.tensor([320.0]))
    ref = pin.project(P[None])[0]
    assert torch.allclose(uv, ref, atol=1e-6), f"worst {float((uv - ref).abs().max()):.3g} px"
    assert depth.dtype == torch.float64


@pytest.mark.parametrize("shape", [(), (5,), (2, 3, 4)])
def test_project_batch_shapes(shape: tuple[int, ...]) -> None:
    cam = _distorted_camera()
    P = torch.randn(*shape, 3, dtype=torch.float32) * 100
    uv, depth = cam.project(P)
    assert uv.shape == (*shape, 2) and depth.shape == shape and uv.dtype == torch.float32


def test_project_gradients_flow() -> None:
    cam = _distorted_camera()
    P = torch.tensor(_points(2, 5), dtype=torch.float64, requires_grad=True)
    uv, _ = cam.project(P)
    uv.sum().backward()
    assert P.grad is not None and torch.isfinite(P.grad).all()


def test_rays_hit_the_pixel_they_belong_to() -> None:
    cam = _distorted_camera()
    o, d = cam.rays()
    assert o.shape == d.shape == (240, 320, 3) and d.dtype == np.float32
    v, u = np.mgrid[0:240:17, 0:320:23]
    P = o[v, u].astype(np.float64) + 1750.0 * d[v, u].astype(np.float64)
    uv, depth = cam.project(P)
    np.testing.assert_allclose(depth, 1750.0, rtol=1e-5)
    err = np.abs(uv - np.stack([u, v], -1))
    assert err.max() < 1e-2, f"worst {err.max():.3g} px"


def test_default_and_tiny_rigs() -> None:
    for path, size in ((DEFAULT, (640, 480)), (TINY, (160, 120))):
        rig = load_rig(path)
        assert len(rig) == 4 and len(rig.pairs) == 2
        for c in rig:
            assert c.image_size == size
            dist = np.linalg.norm(c.center_mm - np.array([200.0, 200.0, -150.0]))
            assert 1800 < dist < 2300
        for a, b in rig.pairs:
            base = np.linalg.norm(rig[a].center_mm - rig[b].center_mm)
            assert 200 <= base <= 300
            # the left camera is on its partner's negative-x side
            rel = rig[a].T_cam_world @ np.append(rig[b].center_mm, 1.0)
            assert rel[0] > 0
        # both pairs see the arm workspace: these points project inside every image
        uvz = [c.project(np.array([[0.0, 0, 0], [500, 300, -400], [300, 600, 0]])) for c in rig]
        for uv, z in uvz:
            assert (
                (z > 0).all()
                and (uv >= 0).all()
                and (uv[:, 0] < size[0]).all()
                and (uv[:, 1] < size[1]).all()
            )


def test_calibration_round_trip(tmp_path: Path) -> None:
    rig = Rig((_distorted_camera(), *load_rig(TINY).cameras), (("cam0", "cam1"), ("d", "cam2")))
    path = tmp_path / "calibration.yaml"
    write_calibration(rig, path)
    # OpenCV reads it directly
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert fs.getNode("K_d").mat().shape == (3, 3)
    fs.release()
    back = read_calibration(path)
    assert back.names == rig.names and back.pairs == rig.pairs
    for a, b in zip(rig, back, strict=True):
        np.testing.assert_allclose(a.K, b.K)
        np.testing.assert_allclose(a.dist, b.dist)
        np.testing.assert_allclose(a.T_world_cam, b.T_world_cam, atol=1e-9)
        assert a.image_size == b.image_size
    assert not list(tmp_path.glob(".*"))  # no temporary files left behind


def _write_fs(path: Path, entries: dict[str, object]) -> None:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in entries.items():
        if isinstance(v, list):
            fs.startWriteStruct(k, cv2.FileNode_SEQ)
            for x in v:
                fs.write("", x)
            fs.endWriteStruct()
        else:
            fs.write(k, v)
    fs.release()


def _good_entries() -> dict[str, object]:
    return {
        "names": ["a"],
        "K_a": np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]]),
        "dist_a": np.zeros((1, 5)),
        "R_a": np.zeros((3, 1)),
        "T_a": np.array([[0.0], [0.0], [1000.0]]),
        "width_a": 100,
        "height_a": 80,
    }


def test_read_calibration_accepts_rodrigues_only(tmp_path: Path) -> None:
    p = tmp_path / "c.yaml"
    _write_fs(p, _good_entries())
    rig = read_calibration(p)
    np.testing.assert_allclose(rig["a"].center_mm, [0, 0, -1000])


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"K_a": None}, "'K_a' missing"),
        ({"K_a": np.eye(4)}, "'K_a' has shape (4, 4)"),
        ({"T_a": np.zeros((2, 1))}, "'T_a' has shape (2, 1)"),
        ({"width_a": None}, "'width_a' missing"),
        ({"names": None}, "'names' missing"),
        ({"dist_a": np.zeros((1, 7))}, "'dist_a' has shape (1, 7)"),
    ],
)
def test_bad_calibration_names_file_and_key(
    tmp_path: Path, change: dict[str, object], message: str
) -> None:
    entries = _good_entries()
    for k, v in change.items():
        if v is None:
            del entries[k]
        else:
            entries[k] = v
    p = tmp_path / "bad.yaml"
    _write_fs(p, entries)
    with pytest.raises(CalibrationError) as info:
        read_calibration(p)
    assert message in str(info.value) and str(p) in str(info.value)


def test_unreadable_calibration(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="not found"):
        read_calibration(tmp_path / "nope.yaml")
    p = tmp_path / "broken.yaml"
    p.write_text("%YAML:1.0\n---\nfoo: [1, 2\n")
    with pytest.raises(CalibrationError, match=str(p)):
        read_calibration(p)


def test_rig_config_errors(tmp_path: Path) -> None:
    p = tmp_path / "rig.yaml"
    p.write_text("cameras:\n  - name: a\n    fx: 100\n    focal: 3\n")
    with pytest.raises(ConfigError, match="focal"):
        load_rig(p)
    p.write_text("cameras:\n  - name: a\n    fx: 100\n")
    with pytest.raises(ConfigError, match="missing pose"):
        load_rig(p)
    p.write_text(
        "cameras:\n  - name: a\n    fx: 100\n    eye_mm: [0, 1000, 0]\n    target_mm: [0, 0, 0]\npairs:\n  - [a, b]\n"
    )
    with pytest.raises(ConfigError, match="unknown camera 'b'"):
        load_rig(p)


def test_camera_validation() -> None:
    with pytest.raises(ValueError, match="K"):
        Camera("x", np.eye(2), np.zeros(5), np.eye(4), 10, 10)
    with pytest.raises(ValueError, match="rigid"):
        Camera("x", np.eye(3), np.zeros(5), np.diag([1.0, 1, -1, 1]), 10, 10)
    with pytest.raises(ValueError, match="parallel"):
        Camera.look_at("x", (0, 0, 1000), (0, 0, 0))
