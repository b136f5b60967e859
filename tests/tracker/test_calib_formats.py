"""anipose calib.toml and EasyMocap intri/extri.yml: files written by those tools' own conventions."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from armtrack.tracker.sensing import calib_formats as cf
from armtrack.tracker.sensing.cameras import CalibrationError, Camera, Rig, write_calibration

# Two cameras, world → camera (Rodrigues, translation), in the file's own numbers (6 decimals).
CAMS = [
    {
        "name": "A",
        "size": (1280, 1024),
        "K": [[1358.803711, 0.0, 639.5], [0.0, 1361.204102, 511.5], [0.0, 0.0, 1.0]],
        "dist": [-0.213449, 0.104812, 0.000912, -0.001203, -0.021337],
        "rvec": [1.671254, 0.341285, -0.212098],
        "tvec_m": [0.124914, 0.014632, 2.364812],
    },
    {
        "name": "B",
        "size": (1280, 1024),
        "K": [[1349.114258, 0.0, 644.120117], [0.0, 1349.114258, 508.998535], [0.0, 0.0, 1.0]],
        "dist": [-0.198431, 0.091207, 0.0, 0.0, 0.0],
        "rvec": [1.702311, -0.112584, 0.151276],
        "tvec_m": [-0.351278, 0.021915, 2.401266],
    },
]


def _fmt(v) -> str:
    return ", ".join(f"{x:.6f}" for x in np.ravel(v))


def _anipose_text(scale: float = 1000.0) -> str:
    """As aniposelib's CameraGroup.dump writes it (the uiri ``toml`` package's style)."""
    out = []
    for i, c in enumerate(CAMS):
        K = c["K"]
        t = np.array(c["tvec_m"]) * scale
        out += [
            f"[cam_{i}]",
            f'name = "{c["name"]}"',
            f"size = [ {c['size'][0]}, {c['size'][1]},]",
            "matrix = [ " + ", ".join(f"[ {_fmt(r)},]" for r in K) + ",]",
            f"distortions = [ {_fmt(c['dist'])},]",
            f"rotation = [ {_fmt(c['rvec'])},]",
            f"translation = [ {', '.join(repr(float(x)) for x in t)},]",
            "",
        ]
    out += ["[metadata]", "adjusted = false", "error = 0.41234", ""]
    return "\n".join(out)


def _mat(key: str, m) -> str:
    m = np.atleast_2d(np.asarray(m, dtype=float))
    return (
        f"{key}: !!opencv-matrix\r\n  rows: {m.shape[0]}\r\n  cols: {m.shape[1]}\r\n  dt: d\r\n"
        f"  data: [{_fmt(m)}]\r\n"
    )


def _easymocap(tmp: Path, *, rot=True, rvec=True, hw=True, drop=None) -> tuple[Path, Path]:
    """intri.yml / extri.yml as EasyMocap's FileStorage writes them (by hand, CRLF, 6 decimals)."""
    names = "names:\r\n" + "".join(f'  - "{c["name"]}"\r\n' for c in CAMS)
    intri, extri = "%YAML:1.0\r\n---\r\n" + names, "%YAML:1.0\r\n---\r\n" + names
    for c in CAMS:
        n = c["name"]
        intri += _mat(f"K_{n}", c["K"]) + _mat(f"dist_{n}", [c["dist"]])
        if hw:
            intri += f"H_{n}: {c['size'][1]}\r\nW_{n}: {c['size'][0]}\r\n"
        if drop != n:
            if rvec:
                extri += _mat(f"R_{n}", np.reshape(c["rvec"], (3, 1)))
            if rot:
                R = np.round(cv2.Rodrigues(np.array(c["rvec"]))[0], 6)
                extri += _mat(f"Rot_{n}", R)
            extri += _mat(f"T_{n}", np.reshape(c["tvec_m"], (3, 1)))
    tmp.mkdir(parents=True, exist_ok=True)
    pi, pe = tmp / "intri.yml", tmp / "extri.yml"
    pi.write_bytes(intri.encode())
    pe.write_bytes(extri.encode())
    return pi, pe


def _points_m(seed: int = 0) -> np.ndarray:
    """World points (m) in front of both cameras."""
    rng = np.random.default_rng(seed)
    return rng.uniform([-0.3, -0.3, -0.3], [0.3, 0.3, 0.3], size=(200, 3))


def _check_projection(rig: Rig, tvec_scale: float) -> None:
    """Our Camera.project (mm) equals cv2.projectPoints with the file's own numbers (m)."""
    P = _points_m()
    for c in CAMS:
        cam = rig[c["name"]]
        ref, _ = cv2.projectPoints(
            P,
            np.array(c["rvec"]),
            np.array(c["tvec_m"]) * tvec_scale,
            np.array(c["K"]),
            np.array(c["dist"]),
        )
        uv, depth = cam.project(P * 1000.0)
        assert (depth > 0).all()
        err = np.abs(uv - ref.reshape(-1, 2))
        assert err.max() < 1e-6, f"{c['name']}: worst |Δuv| {err.max():.3g} px"
        assert (cam.width, cam.height) == c["size"]


def test_anipose_file_matches_opencv_projection(tmp_path: Path) -> None:
    p = tmp_path / "calib.toml"
    p.write_text(_anipose_text(scale=1000.0))
    rig = cf.read_anipose(p)  # mm by default
    assert rig.names == ("A", "B")
    _check_projection(rig, 1.0)


def test_anipose_units_metres(tmp_path: Path) -> None:
    p = tmp_path / "calib.toml"
    p.write_text(_anipose_text(scale=1.0))
    rig_m = cf.read_anipose(p, units="m")
    _check_projection(rig_m, 1.0)
    rig_mm = cf.read_anipose(p)  # the same numbers read as mm: centres 1000× closer
    ratio = np.linalg.norm(rig_m["A"].center_mm) / np.linalg.norm(rig_mm["A"].center_mm)
    assert ratio == pytest.approx(1000.0)


def test_easymocap_files_match_opencv_projection(tmp_path: Path) -> None:
    rig = cf.read_easymocap(*_easymocap(tmp_path))  # metres by default
    assert rig.names == ("A", "B")
    _check_projection(rig, 1.0)


def test_easymocap_rot_only_and_size_option(tmp_path: Path) -> None:
    pi, pe = _easymocap(tmp_path, rvec=False, hw=False)
    with pytest.raises(CalibrationError, match=r"no W_A/H_A.*--size"):
        cf.read_easymocap(pi, pe)
    rig = cf.read_easymocap(pi, pe, image_size=(1280, 1024), units="mm")
    ref = cf.read_easymocap(*_easymocap(tmp_path / "full"), units="mm")
    for a, b in zip(rig, ref, strict=True):  # Rot_ has 6 decimals: re-orthonormalised, close
        np.testing.assert_allclose(a.T_world_cam, b.T_world_cam, atol=1e-5)
        np.testing.assert_allclose(
            a.T_world_cam[:3, :3].T @ a.T_world_cam[:3, :3], np.eye(3), atol=1e-12
        )


@pytest.mark.parametrize("units", ["mm", "cm", "m"])
def test_round_trip_rig_file_rig(tmp_path: Path, units: str) -> None:
    rig = cf.read_easymocap(*_easymocap(tmp_path))
    cf.write_anipose(rig, tmp_path / "out.toml", units=units)
    cf.write_easymocap(rig, tmp_path / "em", units=units)
    back = [
        cf.read_anipose(tmp_path / "out.toml", units=units, pairs=rig.pairs),
        cf.read_easymocap(tmp_path / "em/intri.yml", tmp_path / "em/extri.yml", units=units),
    ]
    for b in back:
        assert b.names == rig.names and b.pairs == rig.pairs
        for x, y in zip(b, rig, strict=True):
            np.testing.assert_allclose(x.K, y.K, rtol=0, atol=1e-9)
            np.testing.assert_allclose(x.dist, y.dist, rtol=0, atol=1e-12)
            np.testing.assert_allclose(x.T_world_cam, y.T_world_cam, rtol=0, atol=1e-9)
            assert x.image_size == y.image_size


def test_written_toml_is_plain_toml_aniposelib_reads(tmp_path: Path) -> None:
    """Our writer's output parses as TOML with aniposelib's keys and shapes."""
    import tomllib

    p = tmp_path / "calib.toml"
    p.write_text(_anipose_text())
    cf.write_anipose(cf.read_anipose(p), tmp_path / "w.toml")
    doc = tomllib.loads((tmp_path / "w.toml").read_text())
    assert sorted(doc) == ["cam_0", "cam_1"]
    c = doc["cam_0"]
    assert c["name"] == "A" and c["size"] == [1280, 1024]
    assert np.shape(c["matrix"]) == (3, 3) and len(c["distortions"]) == 5
    np.testing.assert_allclose(c["rotation"], CAMS[0]["rvec"], atol=1e-9)
    np.testing.assert_allclose(c["translation"], np.array(CAMS[0]["tvec_m"]) * 1000, atol=1e-6)


def test_convention_pairs_default_neighbours_left_right() -> None:
    cams = [
        Camera.look_at(n, (x, 2000, 0), (0, 0, 0))
        for n, x in (("c0", 300), ("c1", 100), ("c2", -100), ("c3", -300))
    ]
    # Looking along -Y, world +X is the image's left: c0 is the left camera of (c0, c1).
    assert cf.default_pairs(cams) == (("c0", "c1"), ("c2", "c3"))
    assert cf.default_pairs(cams[::-1]) == (("c2", "c3"), ("c0", "c1"))
    assert cf.default_pairs(cams[:3]) == (("c0", "c1"),)  # an odd last camera stays unpaired
    rig = cf._rig(cams, cf.parse_pairs("1-0,c3:c2"), "test")
    assert rig.pairs == (("c0", "c1"), ("c2", "c3"))
    assert cf._rig(cams, cf.parse_pairs("none"), "test").pairs == ()


def test_read_any_dispatch(tmp_path: Path) -> None:
    p = tmp_path / "calib.toml"
    p.write_text(_anipose_text())
    a = cf.read_any([p], pairs=[(0, 1)])
    _easymocap(tmp_path)
    b = cf.read_any([tmp_path])
    write_calibration(a, tmp_path / "calibration.yaml")
    c = cf.read_any([tmp_path / "calibration.yaml"])
    assert a.names == b.names == c.names and c.pairs == a.pairs
    np.testing.assert_allclose(a["B"].T_world_cam, b["B"].T_world_cam, atol=1e-6)
    with pytest.raises(CalibrationError, match="not a known calibration"):
        cf.read_any([tmp_path / "x.txt"])
    with pytest.raises(CalibrationError, match="in mm"):
        cf.read_any([tmp_path / "calibration.yaml"], units="m")


# ---- bad files: one clear CalibrationError naming the file, the camera and the fix -------------
def _toml_with(tmp_path: Path, old: str, new: str) -> Path:
    text = _anipose_text()
    assert old in text
    p = tmp_path / "calib.toml"
    p.write_text(text.replace(old, new, 1))
    return p


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ('name = "A"\n', "", r"\[cam_0\]: missing \['name'\]"),
        (
            "rotation = [ 1.671254",
            "rotation = [ 1.671254, 0.0",
            r"camera 'A'.*rotation.*shape \(3,\)",
        ),
        (
            "matrix = [ [ 1358.803711, 0.000000, 639.500000,],",
            "matrix = [",
            r"'A'.*matrix.*\(2, 3\)",
        ),
        (
            "size = [ 1280, 1024,]",
            "size = [ 1280.5, 1024,]",
            r"'A'.*size: expected positive integers",
        ),
        ('name = "A"', 'name = "A"\nfisheye = true', r"fisheye.*recalibrate"),
        ('name = "B"', 'name = "A"', r"names \['A'\] appear more than once"),
        ("[cam_0]", "cam_x = 3\n[cam_0]", r"\[cam_x\]: expected a camera table"),
        (
            "distortions = [ -0.213449",
            "distortions = [ 0.1, 0.1, 0.1, 0.1, 0.1, 0.3, -0.213449",
            r"k4",
        ),
        ("[cam_0]", "[cam_0", r"not a readable anipose calib.toml"),
    ],
)
def test_anipose_bad_files(tmp_path: Path, old: str, new: str, message: str) -> None:
    p = _toml_with(tmp_path, old, new)
    with pytest.raises(CalibrationError, match=message) as info:
        cf.read_anipose(p)
    assert str(p) in str(info.value)


def test_bad_files_missing_and_empty(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="not found"):
        cf.read_anipose(tmp_path / "none.toml")
    (tmp_path / "m.toml").write_text("[metadata]\nerror = 1.0\n")
    with pytest.raises(CalibrationError, match="no camera tables"):
        cf.read_anipose(tmp_path / "m.toml")
    (tmp_path / "b.toml").write_bytes(b"\xff\xfe[cam_0]")
    with pytest.raises(CalibrationError, match="not a readable"):
        cf.read_anipose(tmp_path / "b.toml")
    with pytest.raises(CalibrationError, match="units: expected one of"):
        cf.read_anipose(tmp_path / "m.toml", units="inch")


def test_easymocap_missing_camera_entry(tmp_path: Path) -> None:
    pi, pe = _easymocap(tmp_path, drop="B")
    with pytest.raises(CalibrationError, match=r"extri.yml: camera 'B': key 'R_B' missing") as info:
        cf.read_easymocap(pi, pe)
    assert "remove 'B'" in str(info.value)


def test_easymocap_wrong_shape_and_unknown_name(tmp_path: Path) -> None:
    pi, pe = _easymocap(tmp_path)
    text = pi.read_text()
    pi.write_text(
        text.replace(
            "K_A: !!opencv-matrix\n  rows: 3\n  cols: 3",
            "K_A: !!opencv-matrix\n  rows: 1\n  cols: 9",
        )
    )
    with pytest.raises(
        CalibrationError, match=r"intri.yml: camera 'A': key 'K_A' has shape \(1, 9\)"
    ):
        cf.read_easymocap(pi, pe)
    pi.write_text(text)
    pe.write_text(pe.read_text().replace('- "B"', '- "C"'))
    with pytest.raises(CalibrationError, match=r"camera 'B' of intri.yml is not in 'names'"):
        cf.read_easymocap(pi, pe)
    pe.write_text(pe.read_text().replace('- "C"', '- "B"'))
    with pytest.raises(CalibrationError, match=r"unknown camera 'Z'; cameras are \['A', 'B'\]"):
        cf.read_easymocap(pi, pe, pairs=[("A", "Z")])
    with pytest.raises(CalibrationError, match=r"index 2 out of range"):
        cf.read_easymocap(pi, pe, pairs=[(0, 2)])


def test_easymocap_improper_rotation(tmp_path: Path) -> None:
    pi, pe = _easymocap(tmp_path, rvec=False)
    R = np.round(cv2.Rodrigues(np.array(CAMS[0]["rvec"]))[0], 6)
    text = pe.read_text()
    pe.write_text(text.replace(_fmt(R), _fmt(-R)))  # a reflection: det -1
    with pytest.raises(
        CalibrationError,
        match=r"extri.yml: camera 'A': Rot_A: the rotation is a reflection.*proper rotation",
    ):
        cf.read_easymocap(pi, pe)
    pe.write_text(text.replace(_fmt(R), _fmt(2 * R)))
    with pytest.raises(CalibrationError, match=r"not orthonormal"):
        cf.read_easymocap(pi, pe)


def test_easymocap_r_and_rot_disagree(tmp_path: Path) -> None:
    pi, pe = _easymocap(tmp_path)
    text = pe.read_text()
    pe.write_text(text.replace(_fmt(CAMS[1]["rvec"]), _fmt([0.0, 0.0, 0.0]), 1))
    with pytest.raises(
        CalibrationError, match=r"camera 'B': R_B \(Rodrigues\) and Rot_B are different"
    ):
        cf.read_easymocap(pi, pe)


def test_parse_pairs_errors() -> None:
    assert cf.parse_pairs("0-1, 2-3") == [(0, 1), (2, 3)]
    with pytest.raises(CalibrationError, match="0-1,2-3"):
        cf.parse_pairs("0_1")


def test_cli_export_import_round_trip(tmp_path: Path) -> None:
    """``armtrack calib export`` then ``calib import`` gives back the sample scene's rig."""
    import typer
    from typer.testing import CliRunner

    from armtrack.tracker.cli import calib
    from armtrack.tracker.sensing.cameras import read_calibration

    app = typer.Typer()
    app.callback()(lambda: None)
    calib.register(app)
    src = Path(__file__).resolve().parents[2] / "sample_scenes/inverted_arm/calibration.yaml"
    rig = read_calibration(src)
    run = CliRunner().invoke
    for to, files in (("anipose", ["an/calib.toml"]), ("easymocap", ["em"])):
        out = tmp_path / files[0].split("/")[0]
        res = run(app, ["calib", "export", str(src), "--to", to, "-o", str(out)])
        assert res.exit_code == 0, res.output
        dst = tmp_path / f"{to}.yaml"
        args = ["calib", "import", *(str(tmp_path / f) for f in files), "-o", str(dst)]
        res = run(app, [*args, "--pairs", ",".join(f"{a}:{b}" for a, b in rig.pairs)])
        assert res.exit_code == 0, res.output
        back = read_calibration(dst)
        assert back.names == rig.names and back.pairs == rig.pairs
        for x, y in zip(back, rig, strict=True):
            np.testing.assert_allclose(x.T_world_cam, y.T_world_cam, rtol=0, atol=1e-9)
            np.testing.assert_allclose(x.K, y.K, rtol=0, atol=1e-12)
    res = run(app, ["calib", "import", str(tmp_path / "em"), "--pairs", "0-9", "-o", str(dst)])
    assert res.exit_code == 2 and "index 9 out of range" in res.output
