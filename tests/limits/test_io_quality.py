"""Marker dropouts: zeros, NaN, far jumps and segment-length changes are found, counted and left
out of fits (never fitted silently); a clean session is unchanged by the check."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from armtrack.errors import InputError
from armtrack.limits import quaternion_to_matrix
from armtrack.limits import workflows as wf
from armtrack.limits.io import write_markers_csv
from armtrack.limits.io.preprocess import Preprocessing, read_session_frames
from armtrack.limits.io.quality import marker_quality
from armtrack.limits.synth import SyntheticSubject

QUICK = ["guided.steps=20", "guided.refine_rounds=0", "guided.grid=32"]


def arm(n: int = 200, seed: int = 0) -> dict[str, np.ndarray]:
    """Smooth lab markers: a 300 mm upper arm swinging slowly, forearm 250 mm flexed 90°."""
    q = SyntheticSubject().sample_valid(n, torch.Generator().manual_seed(seed))
    r = quaternion_to_matrix(q).numpy()
    shoulder = np.tile([0.0, 1400.0, 200.0], (n, 1))
    elbow = shoulder + 300.0 * r[:, :, 0]
    return {"shoulder": shoulder, "elbow": elbow, "wrist": elbow - 250.0 * r[:, :, 2]}


def still(n: int = 50) -> dict[str, np.ndarray]:
    t = np.linspace(0, 1, n)[:, None]
    shoulder = np.tile([0.0, 1400.0, 200.0], (n, 1))
    elbow = shoulder + [0.0, -300.0, 0.0] + 20.0 * t * [1.0, 0.0, 0.0]
    return {"shoulder": shoulder, "elbow": elbow, "wrist": elbow + np.array([250.0, 0.0, 0.0])}


def test_zero_nan_jump_segment_are_found_and_counted() -> None:
    m = still()
    m["wrist"][5] = 0.0
    m["elbow"][10, 1] = np.nan
    m["wrist"][20] += [0.0, 0.0, 400.0]  # a ghost: 400 mm in 10 ms is 40 m/s
    m["elbow"][30] += [0.0, 0.0, 200.0]  # without a speed check ...
    q = marker_quality(m, 100.0, max_speed_mm_s=1e9)
    assert q.counts() == {"zero": 1, "nan": 1, "jump": 0, "segment": 2}  # ... not the lengths
    assert q.bad_frames[[5, 10, 30]].all()
    q = marker_quality(m, 100.0, segment_tolerance=np.inf)
    by = q.report()["by_marker"]
    assert by["wrist"] == {"zero": 1, "jump": 1} and q.flags["wrist"]["jump"][20]
    assert (
        q.flags["elbow"]["jump"][30] and not q.flags["wrist"]["jump"][21]
    )  # the next frame is fine
    masked = q.masked(m)
    assert np.isnan(masked["wrist"][[5, 20]]).all() and np.isfinite(masked["wrist"][21]).all()


def test_no_rate_skips_the_speed_check_and_bad_bounds_are_refused() -> None:
    m = still()
    m["wrist"][20] += [0.0, 0.0, 400.0]
    assert marker_quality(m, None, segment_tolerance=10.0).counts()["jump"] == 0
    for kw in ({"max_speed_mm_s": 0.0}, {"segment_tolerance": -1.0}):
        with pytest.raises(InputError, match="expected a positive"):
            marker_quality(m, 100.0, **kw)
    with pytest.raises(InputError, match="rate"):
        marker_quality(m, -5.0)
    with pytest.raises(InputError, match=r"expected shape \(frames, 3\)"):
        marker_quality({"wrist": np.zeros((4, 2))}, 100.0)


def test_clean_session_is_unchanged(tmp_path: Path) -> None:
    p = tmp_path / "clean.csv"
    write_markers_csv(p, arm(300))
    with_q, _, rep = read_session_frames(p, reference="lab")
    without, _, _ = read_session_frames(
        p, reference="lab", preprocessing=Preprocessing(quality=False)
    )
    assert torch.equal(with_q.quaternions, without.quaternions)
    assert rep["preprocessing"]["quality"]["bad_frames"] == 0


def test_dropouts_are_not_fitted_and_the_fit_report_counts_them(tmp_path: Path) -> None:
    m = arm(300)
    m["wrist"][[3, 50, 51]] = 0.0
    m["elbow"][100] *= 1.5  # upper arm 1.5× its length (a swapped label)
    p = tmp_path / "dropouts.csv"
    write_markers_csv(p, m)
    model = wf.fit_files([p], config=wf.limits_config(None, QUICK), markerset=None)
    fr = model.fit_report["frames"]
    assert fr["dropped_by_reason"]["marker dropout (zero)"] == 3
    assert fr["dropped_by_reason"]["marker dropout (segment)"] == 1
    assert fr["used"] == 300 - 4 and model.fit_report["samples"] == 296
    q = model.fit_report["inputs"][0]["preprocessing"]["quality"]
    assert q["by_reason"]["zero"] == 3 and q["by_reason"]["segment"] == 1
    assert model.provenance["read_options"]["preprocessing"]["quality"] is True
    # a check judges the same frames the fit used: dropouts are reported, not judged
    rows = wf.check_file(model, p)
    summary = wf.check_summary(rows)
    assert summary["reasons"] == {"marker dropout (zero)": 3, "marker dropout (segment)": 1}
    assert summary["valid"] + summary["invalid"] == fr["used"]
