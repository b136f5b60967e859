"""The real recordings in ../shared/realdata: each reads with its built-in marker set, gives
human-sized arms in millimetres, and goes through ``frames_from_markers``."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from armtrack.limits import frames_from_markers
from armtrack.limits.io import MarkerData, MarkerFileError, read_markers

CASES = {
    # id: (file, read_markers kwargs, frames, rate_hz, source_units, reference)
    "cmu_c3d_right": ("cmu_c3d/cmu_02_05.c3d", {"markerset": "cmu"}, 1854, 120.0, "mm", "isb"),
    "cmu_c3d_left": (
        "cmu_c3d/cmu_02_05.c3d",
        {"markerset": "cmu", "side": "left"},
        1854,
        120.0,
        "mm",
        "isb",
    ),
    "pose2sim_trc": (
        "pose2sim/S00_P00_T01_BalancingTrial_0-100.trc",
        {"markerset": "pose2sim"},
        100,
        60.0,
        "m",
        "lab",
    ),
    "pyomeca_trc": ("pyomeca/markers.trc", {"markerset": "pyomeca"}, 93, 100.0, "mm", "isb"),
    "pyomeca_c3d": (
        "pyomeca/markers_analogs.c3d",
        {"markerset": "pyomeca"},
        580,
        100.0,
        "mm",
        "isb",
    ),
    "cmu_bvh": (
        "cmu_bvh/131_01.bvh",
        {"joint": "RightShoulder", "units": "cmu"},
        994,
        120.0,
        "cmu",
        "lab",
    ),
    "cmu_bvh_left": (
        "cmu_bvh/131_01.bvh",
        {"joint": "LeftShoulder", "units": "cmu", "side": "left"},
        994,
        120.0,
        "cmu",
        "lab",
    ),
}


def _median_length(d: MarkerData, a: str, b: str) -> float:
    return float(np.nanmedian(np.linalg.norm(d.markers[a] - d.markers[b], axis=-1)))


@pytest.mark.parametrize("case", list(CASES))
def test_real_file(realdata: Path, case: str) -> None:
    rel, kw, frames, rate, units, reference = CASES[case]
    d = read_markers(realdata / rel, **kw)
    assert d.n_frames == frames and d.rate_hz == pytest.approx(rate)
    assert d.units == "mm" and d.source_units == units and d.source.endswith(rel)
    assert {"shoulder", "elbow", "wrist"} <= set(d.markers)
    for v in d.markers.values():
        assert v.shape == (frames, 3) and v.dtype == np.float64
    upper, fore = _median_length(d, "shoulder", "elbow"), _median_length(d, "elbow", "wrist")
    assert 200.0 <= upper <= 400.0, f"upper arm {upper:.1f} mm"
    assert 150.0 <= fore <= 350.0, f"forearm {fore:.1f} mm"
    f = frames_from_markers(d.markers, side=kw.get("side", "right"))
    rep = f.report()
    assert rep["reference"] == reference and rep["frames"] == frames
    assert rep["used"] >= 0.5 * frames, rep
    assert sum(rep["dropped_by_reason"].values()) == rep["dropped"]


def test_pyomeca_c3d_drops_missing_wrist(realdata: Path) -> None:
    d = read_markers(realdata / "pyomeca/markers_analogs.c3d", markerset="pyomeca")
    rep = frames_from_markers(d.markers).report()
    assert rep["dropped_by_reason"].get("missing marker wrist", 0) > 0
    assert d.labels["elbow"] == ["Daphnee:EPICl", "Daphnee:EPICm"]


def test_pyomeca_trc_header_mismatch_is_logged(
    realdata: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING, logger="armtrack.limits.io.trc"):
        read_markers(realdata / "pyomeca/markers.trc", markerset="pyomeca")
    assert "NumFrames says 652 but the file has 93 data rows" in caplog.text


def test_cmu_shoulders_on_their_sides(realdata: Path) -> None:
    """In the ISB thorax frame (Z right) the right acromion is at +Z and the left at −Z."""
    import torch

    from armtrack.limits import thorax_frame

    for side, sign in (("right", 1.0), ("left", -1.0)):
        m = read_markers(realdata / "cmu_c3d/cmu_02_05.c3d", markerset="cmu", side=side).markers
        t = thorax_frame(*(torch.from_numpy(m[k]) for k in ("IJ", "PX", "C7", "T8")))
        lateral = torch.einsum("fj,fj->f", t[..., :, 2], torch.from_numpy(m["shoulder"] - m["IJ"]))
        assert sign * float(np.nanmedian(lateral.numpy())) > 100.0


def test_real_c3d_without_markerset_lists_labels(realdata: Path) -> None:
    with pytest.raises(MarkerFileError) as err:
        read_markers(realdata / "cmu_c3d/cmu_02_05.c3d")
    msg = str(err.value)
    assert "TakeoMonday:RSHO" in msg and "--markerset" in msg and "cmu" in msg


def test_cmu_bvh_default_units_warn(realdata: Path, caplog: pytest.LogCaptureFixture) -> None:
    """The CMU BVH is in the ASF unit (1/0.45 inch), not metres: the default warns and says so."""
    with caplog.at_level(logging.WARNING, logger="armtrack.limits.io.bvh"):
        d = read_markers(realdata / "cmu_bvh/131_01.bvh", joint="RightShoulder")
    assert "probably in 'cmu'" in caplog.text
    assert _median_length(d, "shoulder", "elbow") > 4000.0
