"""Marker sets: midpoints, prefix stripping, case fallback, sides, built-ins, and their errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from armtrack.limits.io import (
    BUILTIN_MARKERSETS,
    LabelledPoints,
    MarkerFileError,
    apply_markerset,
    load_markerset,
    read_markers,
    write_markers_csv,
)


def _raw(labels: list[str], n: int = 4, seed: int = 0) -> LabelledPoints:
    rng = np.random.default_rng(seed)
    pts = rng.normal(scale=100.0, size=(n, len(labels), 3))
    return LabelledPoints(labels, pts, np.arange(n), 100.0, "rec.c3d", "mm")


def test_midpoint_and_prefix_stripping() -> None:
    raw = _raw(["TakeoMonday:RSHO", "TakeoMonday:RELB", "TakeoMonday:RWRA", "TakeoMonday:RWRB"])
    raw.points[2, 3] = np.nan
    d = apply_markerset(
        raw, load_markerset({"shoulder": "RSHO", "elbow": "RELB", "wrist": ["RWRA", "RWRB"]})
    )
    np.testing.assert_allclose(d.markers["wrist"][:2], raw.points[:2, 2:4].mean(axis=1))
    assert np.isnan(d.markers["wrist"][2]).all() and np.isfinite(d.markers["wrist"][3]).all()
    assert d.labels == {
        "shoulder": ["TakeoMonday:RSHO"],
        "elbow": ["TakeoMonday:RELB"],
        "wrist": ["TakeoMonday:RWRA", "TakeoMonday:RWRB"],
    }
    assert d.rate_hz == 100.0 and d.markers["shoulder"].shape == (4, 3)


def test_case_insensitive_fallback_and_exact_first() -> None:
    raw = _raw(["S:relb", "S:RELB_x", "S:Rsho", "S:RSHO", "S:rwra"])
    d = apply_markerset(raw, load_markerset({"shoulder": "RSHO", "elbow": "RELB", "wrist": "RWRA"}))
    assert d.labels == {"shoulder": ["S:RSHO"], "elbow": ["S:relb"], "wrist": ["S:rwra"]}


def test_full_label_disambiguates_two_subjects() -> None:
    raw = _raw(["A:GH", "B:GH", "A:LE", "A:US"])
    ms = {"shoulder": "GH", "elbow": "LE", "wrist": "US"}
    with pytest.raises(MarkerFileError, match=r"ambiguous: A:GH, B:GH"):
        apply_markerset(raw, load_markerset(ms))
    d = apply_markerset(raw, load_markerset({**ms, "shoulder": "B:GH"}))
    assert d.labels["shoulder"] == ["B:GH"]


def test_missing_labels_named_in_one_error() -> None:
    raw = _raw(["S:RSHO", "S:RELB", "S:CLAV"])
    with pytest.raises(MarkerFileError) as err:
        apply_markerset(raw, load_markerset("cmu"))
    msg = str(err.value)
    for needle in (
        "rec.c3d",
        "marker set cmu",
        "RWRA (for wrist)",
        "RWRB (for wrist)",
        "STRN (for PX)",
        "C7 (for C7)",
        "T10 (for T8)",
        "3 labels: S:RSHO, S:RELB, S:CLAV",
        "--markerset",
    ):
        assert needle in msg, f"{needle!r} not in {msg!r}"
    assert "RSHO (for" not in msg


def test_long_label_list_is_shortened() -> None:
    raw = _raw([f"M{i}" for i in range(100)])
    with pytest.raises(MarkerFileError, match=r"M29, … \(70 more\)"):
        apply_markerset(raw, None)


def test_no_markerset_direct_match() -> None:
    raw = _raw(["X:Shoulder", "X:elbow", "X:WRIST", "X:C7", "X:other"])
    d = apply_markerset(raw, None)
    assert sorted(d.markers) == ["C7", "elbow", "shoulder", "wrist"]
    with pytest.raises(MarkerFileError) as err:
        apply_markerset(_raw(["X:Shoulder", "X:elbow"]), None)
    msg = str(err.value)
    for needle in (
        "no marker set given",
        "wrist",
        "X:Shoulder, X:elbow",
        "--markerset",
        *BUILTIN_MARKERSETS,
    ):
        assert needle in msg


def test_sides_and_flat() -> None:
    ms = {"IJ": "CLAV", "right": {"shoulder": "RSHO"}, "left": {"shoulder": "LSHO", "IJ": "CLAV2"}}
    assert load_markerset(ms, side="right").entries == {"IJ": ["CLAV"], "shoulder": ["RSHO"]}
    assert load_markerset(ms, side="left").entries == {"IJ": ["CLAV2"], "shoulder": ["LSHO"]}
    assert load_markerset({"shoulder": "GH"}, side="left").entries == {"shoulder": ["GH"]}


@pytest.mark.parametrize("name", BUILTIN_MARKERSETS)
@pytest.mark.parametrize("side", ["right", "left"])
def test_builtins_load(name: str, side: str) -> None:
    ms = load_markerset(name, side=side)  # type: ignore[arg-type]
    assert {"shoulder", "elbow", "wrist"} <= set(ms.entries) and ms.name == name


def test_builtin_contents() -> None:
    assert load_markerset("isb").entries["elbow"] == ["LE", "ME"]
    cmu = load_markerset("CMU", side="left").entries
    assert cmu["wrist"] == ["LWRA", "LWRB"] and cmu["T8"] == ["T10"] and cmu["IJ"] == ["CLAV"]
    assert load_markerset("pose2sim", side="left").entries["shoulder"] == ["LShoulder"]
    assert load_markerset("pyomeca").entries["wrist"] == ["STYLr", "STYLu"]
    aberdeen = load_markerset("aberdeen").entries
    assert aberdeen["shoulder"] == ["gu"] and aberdeen["elbow"] == ["EpL", "EpM"]


@pytest.mark.parametrize(
    ("ms", "needle"),
    [
        ({"shoulder": "GH", "hand": "X"}, "unknown key 'hand'"),
        ({"shoulder": "GH", "right": {"finger": "X"}}, "unknown key 'right.finger'"),
        ({"shoulder": 3}, "shoulder: expected a file label"),
        ({"elbow": []}, "elbow: expected a file label"),
        ({"right": ["a"]}, "right.: expected a mapping"),
        ({}, "no markers for side"),
    ],
)
def test_markerset_errors(ms: dict, needle: str) -> None:
    with pytest.raises(MarkerFileError) as err:
        load_markerset(ms)
    assert needle in str(err.value)


def test_markerset_yaml_file(tmp_path: Path) -> None:
    p = tmp_path / "set.yaml"
    p.write_text("shoulder: GH\nelbow: [LE, ME]\nwrist: US\n")
    assert load_markerset(p).entries["elbow"] == ["LE", "ME"]
    assert load_markerset(str(p)).name == str(p)
    p.write_text("shoulder: [GH\n")
    with pytest.raises(MarkerFileError, match="not valid YAML at line"):
        load_markerset(p)
    p.write_text("shoulder: GH\nwirst: US\n")
    with pytest.raises(MarkerFileError, match="unknown key 'wirst'"):
        load_markerset(p)
    with pytest.raises(MarkerFileError, match=r"marker set not found.*isb, cmu"):
        load_markerset(tmp_path / "nope.yaml")


def test_csv_with_markerset(tmp_path: Path) -> None:
    p = tmp_path / "m.csv"
    rng = np.random.default_rng(1)
    m = {k: rng.normal(size=(3, 3)) for k in ("GH", "LE", "ME", "US")}
    write_markers_csv(p, m, decimals=8)
    d = read_markers(p, markerset={"shoulder": "GH", "elbow": ["LE", "ME"], "wrist": "US"})
    np.testing.assert_allclose(d.markers["elbow"], (m["LE"] + m["ME"]) / 2, atol=1e-7)
    d2 = read_markers(p, units="m")
    np.testing.assert_allclose(d2.markers["GH"], m["GH"] * 1000, atol=1e-4)


def test_read_markers_dispatch_errors(tmp_path: Path) -> None:
    p = tmp_path / "rec.xyz"
    p.write_text("x")
    with pytest.raises(
        MarkerFileError, match=r"unsupported file type '.xyz'; supported: .csv, .c3d, .trc, .bvh"
    ):
        read_markers(p)
    with pytest.raises(MarkerFileError, match="not found"):
        read_markers(tmp_path / "none.c3d")
    q = tmp_path / "m.csv"
    write_markers_csv(q, {"shoulder": np.zeros((1, 3))})
    with pytest.raises(ValueError, match=r"joint: only used for \.bvh"):
        read_markers(q, joint="RightShoulder")
    with pytest.raises(ValueError, match="side"):
        read_markers(q, side="middle")  # type: ignore[arg-type]
