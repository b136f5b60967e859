"""TRC: the tab-separated standard, the comma variant, units, missing cells, and errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from armtrack.limits.io import MarkerFileError, read_markers, read_trc_points

TINY = Path(__file__).resolve().parents[1] / "data" / "io" / "tiny.trc"
ISB_LIKE = {"shoulder": "GH", "elbow": ["LE", "ME"], "wrist": "ME"}


def test_tiny_trc_by_hand() -> None:
    r = read_trc_points(TINY)
    assert r.labels == ["Subj:GH", "Subj:LE", "Subj:ME"]
    assert r.rate_hz == 50.0 and r.source_units == "m" and r.frame_numbers.tolist() == [1, 2, 3]
    assert r.points.shape == (3, 3, 3)
    np.testing.assert_allclose(r.points[0], [[0, 0, 0], [100, -300, 0], [-100, -300, 0]])
    assert np.isnan(r.points[1, 1]).all() and np.isfinite(r.points[1, 2]).all()
    np.testing.assert_allclose(r.points[2, 0], [10, 20, 30])
    np.testing.assert_allclose(r.points[2, 1], [100, -300, 200])
    assert np.isnan(r.points[2, 2]).all()  # the row was cut short


def test_markerset_midpoint_from_trc() -> None:
    d = read_markers(TINY, markerset=ISB_LIKE)
    np.testing.assert_allclose(d.markers["elbow"][0], [0, -300, 0])
    assert np.isnan(d.markers["elbow"][1]).all()  # one of the two markers is missing
    assert d.labels["elbow"] == ["Subj:LE", "Subj:ME"] and d.source_units == "m"


def test_units_override() -> None:
    r = read_trc_points(TINY, units="mm")
    np.testing.assert_allclose(r.points[0, 1], [0.1, -0.3, 0.0])


def _comma(tmp_path: Path) -> Path:
    lines = TINY.read_text().splitlines()
    p = tmp_path / "comma.trc"
    p.write_text("\n".join(line.replace("\t", ",") + ",,," for line in lines) + "\n")
    return p


def test_comma_variant(tmp_path: Path) -> None:
    a, b = read_trc_points(TINY), read_trc_points(_comma(tmp_path))
    assert a.labels == b.labels
    np.testing.assert_array_equal(a.points, b.points)


@pytest.mark.parametrize(
    ("edit", "needles"),
    [
        (lambda t: "", ["empty"]),
        (lambda t: "just text\n", ["line 1", "tab-"]),
        (lambda t: t.replace("PathFileType", "Path"), ["line 1", "PathFileType"]),
        (lambda t: t.replace("Units", "Unitz"), ["line 2", "no 'Units'", "units="]),
        (lambda t: t.replace("\tm\t", "\tfurlong\t"), ["unknown length unit", "furlong"]),
        (lambda t: t.replace("Frame#", "Zzz"), ["line 4", "label row"]),
        (
            lambda t: t.replace("0.04\t0.01", "0.04\tabc"),
            ["line 9", "column 3", "Subj:GH X", "'abc'"],
        ),
        (lambda t: t.replace("0.0\n2\t", "0.0\t7\n2\t"), ["line 7", "at most 11"]),
        (lambda t: t.replace("\n3\t0.04", "\nx\t0.04"), ["line 9", "column 1", "frame number"]),
    ],
)
def test_errors(tmp_path: Path, edit, needles: list[str]) -> None:
    p = tmp_path / "bad.trc"
    p.write_text(edit(TINY.read_text()))
    with pytest.raises(MarkerFileError) as err:
        read_trc_points(p)
    msg = str(err.value)
    assert str(p) in msg
    for needle in needles:
        assert needle in msg, f"{needle!r} not in {msg!r}"


def test_bad_units_option_blames_the_option() -> None:
    with pytest.raises(MarkerFileError) as err:
        read_trc_points(TINY, units="furlong")
    msg = str(err.value)
    assert "--units" in msg and "line 3" not in msg and "mm, cm, dm, m, in" in msg
