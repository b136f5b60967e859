"""Marker preprocessing: short-gap filling, zero-phase low-pass and the SCoRE functional centre
(exact on rigid synthetic segments; refused clearly where it lacks what it needs)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from armtrack.errors import InputError
from armtrack.limits.io import read_markers, write_markers_csv
from armtrack.limits.io.common import MarkerData, MarkerFileError
from armtrack.limits.io.preprocess import (
    Preprocessing,
    fill_gaps,
    lowpass,
    prepare_markers,
    read_session_frames,
    score_centre,
    segment_poses,
)
from armtrack.limits.rotations import axis_angle_to_quaternion, quaternion_to_matrix

REALDATA = Path(__file__).resolve().parents[2].parent / "shared" / "realdata"
PYOMECA = REALDATA / "pyomeca" / "markers_analogs.c3d"


def test_fill_gaps_fills_short_interior_gaps_only() -> None:
    t = np.arange(40.0)
    x = np.stack((t, t**2, t**3), axis=1)
    y = x.copy()
    y[[0, 1]] = np.nan  # at the start: stays
    y[10:13] = np.nan  # 3 frames: filled
    y[20:30] = np.nan  # 10 frames: too long
    cubic, k = fill_gaps(y, 3, "cubic")
    assert k == 3 and np.allclose(cubic[10:13], x[10:13], atol=1e-6)  # a cubic is exact
    assert np.isnan(cubic[[0, 1, 25]]).all()
    lin, _ = fill_gaps(y, 3, "linear")
    assert np.allclose(lin[10:13, 0], t[10:13]) and not np.allclose(lin[10:13, 2], x[10:13, 2])
    assert fill_gaps(y, 0)[1] == 0


def test_lowpass_is_zero_phase_and_checks_the_cutoff() -> None:
    rate = 100.0
    t = np.arange(500) / rate
    clean = 100.0 * np.sin(2 * np.pi * 1.0 * t)
    noisy = clean + 5.0 * np.sin(2 * np.pi * 30.0 * t)
    x = np.stack((noisy, noisy, clean), axis=1)
    x[250] = np.nan  # two runs, filtered separately
    x[251:255] = np.nan
    x[255:262] = np.nan
    y, short = lowpass(x, rate, 6.0, 2)
    ok = np.isfinite(y[:, 0])
    inner = (
        ok & (np.abs(np.arange(500) - 256) > 40) & (np.arange(500) > 40) & (np.arange(500) < 460)
    )
    assert np.abs(y[inner, 0] - clean[inner]).max() < 1.0  # noise gone, no lag
    assert short == 0
    _, short = lowpass(np.stack([clean[:8]] * 3, axis=1), rate, 6.0, 2)
    assert short == 8  # too short for the filter's padding: left as is, counted
    with pytest.raises(InputError, match="below half the sampling rate"):
        lowpass(x, rate, 50.0)


def rigid(n: int = 300, seed: int = 0, noise: float = 0.0):
    """A moving thorax (4 markers) and an upper arm (4 markers) rotating about a centre fixed in
    both; returns thorax, arm markers and the true centre per frame."""
    rng = np.random.default_rng(seed)
    g = torch.Generator().manual_seed(seed)
    t_rot = quaternion_to_matrix(
        axis_angle_to_quaternion(0.2 * (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5))
    ).numpy()
    a_rot = quaternion_to_matrix(
        axis_angle_to_quaternion(2.0 * (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5))
    ).numpy()
    t_org = rng.normal(0, 20, (n, 3)) + np.array([0, 1200, 0])
    thorax_local = np.array([[0, 0, 0], [0, -180, 20], [-120, 20, 0], [-130, -160, 0.0]])
    c_thorax = np.array([-40.0, -30.0, 170.0])  # the centre in thorax coordinates
    centre = np.einsum("nij,j->ni", t_rot, c_thorax) + t_org
    arm_local = np.array([[20, -80, 30], [-10, -150, 40], [30, -200, -20], [0, -290, 35.0]])
    thorax = np.einsum("nij,mj->nmi", t_rot, thorax_local) + t_org[:, None]
    arm = np.einsum("nij,mj->nmi", a_rot, arm_local) + centre[:, None]
    thorax += rng.normal(0, noise, thorax.shape)
    arm += rng.normal(0, noise, arm.shape)
    return thorax, arm, centre


def test_segment_poses_recovers_rigid_motion() -> None:
    thorax, _, _ = rigid(20)
    thorax[4, 2] = np.nan
    R, p, ok = segment_poses(thorax)
    assert not ok[4] and np.isnan(R[4]).all() and ok.sum() == 19
    local = thorax[0] - thorax[0].mean(0)
    back = np.einsum("nij,mj->nmi", R[ok], local) + p[ok][:, None]
    assert np.allclose(back, thorax[ok], atol=1e-9)
    assert np.allclose(np.linalg.det(R[ok]), 1.0)


def test_score_finds_the_fixed_point() -> None:
    thorax, arm, centre = rigid()
    est, info = score_centre(thorax, arm)
    assert np.abs(est - centre).max() < 1e-6 and info["rms_mm"] < 1e-6
    thorax, arm, centre = rigid(noise=1.0, seed=1)
    arm[7] = np.nan  # the arm lost in a frame: the thorax estimate alone
    est, info = score_centre(thorax, arm)
    assert np.median(np.linalg.norm(est - centre, axis=1)) < 2.0 and info["frames"] == 299


def test_score_refuses_what_it_cannot_solve() -> None:
    thorax, arm, _ = rigid()
    with pytest.raises(InputError, match="3 or more markers"):
        score_centre(thorax, arm[:, :2])
    with pytest.raises(InputError, match="only 10 frames"):
        score_centre(thorax[:10], arm[:10])
    still = np.repeat(arm[:1], 300, axis=0)
    with pytest.raises(InputError, match="barely rotates"):
        score_centre(np.repeat(thorax[:1], 300, axis=0), still)


def _data(markers: dict[str, np.ndarray], rate: float | None, source: str = "x.csv") -> MarkerData:
    n = len(next(iter(markers.values())))
    return MarkerData(markers, np.arange(1, n + 1), rate, source)


def test_prepare_markers_refuses_clearly() -> None:
    m = {k: np.zeros((60, 3)) + i for i, k in enumerate(("shoulder", "elbow", "wrist"))}
    with pytest.raises(InputError, match="needs the sampling rate"):
        prepare_markers(_data(m, None), Preprocessing(lowpass_hz=6.0))
    with pytest.raises(InputError, match="thorax markers IJ, PX, C7, T8"):
        prepare_markers(
            _data(m, 100.0), Preprocessing(gh_centre="score", gh_markers=("a", "b", "c"))
        )
    with pytest.raises(InputError, match="at least 3 upper-arm marker"):
        Preprocessing(gh_centre="score", gh_markers=("a",)).check()
    for bad, needle in (
        ({"fill_gaps": -1}, "--fill-gaps"),
        ({"fill_method": "spline"}, "--fill-method"),
        ({"lowpass_hz": 0.0}, "--lowpass-hz"),
        ({"lowpass_order": 0}, "--lowpass-order"),
        ({"gh_centre": "sphere"}, "--gh-centre"),
    ):
        with pytest.raises(InputError, match=needle):
            Preprocessing(**bad).check()  # type: ignore[arg-type]
    thorax = {k: np.zeros((60, 3)) + 10 * i for i, k in enumerate(("IJ", "PX", "C7", "T8"))}
    with pytest.raises(MarkerFileError, match=r"\.c3d or \.trc"):
        prepare_markers(
            _data({**m, **thorax}, 100.0),
            Preprocessing(gh_centre="score", gh_markers=("a", "b", "c")),
        )


def test_gap_filling_on_a_file_is_reported(tmp_path: Path) -> None:
    n = 120
    t = np.arange(n, dtype=float)[:, None]
    shoulder = np.tile([0.0, 1400.0, 200.0], (n, 1))
    elbow = shoulder + [0.0, -300.0, 0.0] + 0.0 * t
    wrist = elbow + np.concatenate(
        (250.0 * np.cos(t / 60), np.zeros((n, 1)), 250.0 * np.sin(t / 60)), axis=1
    )
    wrist[40:42] = np.nan
    p = tmp_path / "gaps.csv"
    write_markers_csv(p, {"shoulder": shoulder, "elbow": elbow, "wrist": wrist})
    _, _, rep = read_session_frames(p, reference="lab", preprocessing=Preprocessing(fill_gaps=3))
    assert rep["used"] == n and rep["preprocessing"]["gaps_filled_frames"]["wrist"] == 2
    _, _, rep = read_session_frames(p, reference="lab")
    assert rep["used"] == n - 2 and rep["dropped_by_reason"] == {"missing marker wrist": 2}


@pytest.mark.skipif(not PYOMECA.is_file(), reason="../shared/realdata is absent")
def test_score_on_a_real_acromion_only_recording() -> None:
    pre = Preprocessing(
        gh_centre="score",
        gh_markers=("DELT", "ARMl", "ARMm", "ARMp_up", "ARMp_do"),
        fill_gaps=10,
        lowpass_hz=6.0,
    )
    data = read_markers(PYOMECA, markerset="pyomeca")
    out = prepare_markers(data, pre)
    gh = out.report["gh_centre"]
    # the centre lies a few cm below the acromion tip and fits both segments to a few mm
    assert 20.0 < gh["median_offset_from_shoulder_marker_mm"] < 100.0, gh
    assert gh["rms_mm"] < 15.0, gh
    _, _, rep = read_session_frames(PYOMECA, markerset="pyomeca", preprocessing=pre)
    assert rep["used"] > 400 and rep["preprocessing"]["gh_centre"]["method"] == "score"
    # seen from the centre instead of the acromion, some frames have a nearly straight elbow
    assert set(rep["dropped_by_reason"]) <= {
        "missing marker wrist",
        "elbow nearly straight (flexion < 20°)",
    }


def test_fit_cli_preprocessing_options_refuse_in_one_line(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from armtrack.cli import app

    n = 80
    shoulder = np.tile([0.0, 1400.0, 200.0], (n, 1))
    elbow = shoulder + np.array([0.0, -300.0, 0.0])
    p = tmp_path / "s.csv"
    write_markers_csv(
        p, {"shoulder": shoulder, "elbow": elbow, "wrist": elbow + np.array([250.0, 0, 0])}
    )
    runner = CliRunner()
    for opts, needle in (
        (["--lowpass-hz", "6"], "needs the sampling rate"),
        (["--gh-centre", "score"], "--gh-markers"),
        (["--fill-gaps", "-2"], "--fill-gaps"),
    ):
        r = runner.invoke(app, ["limits", "fit", str(p), "-o", str(tmp_path / "m.json"), *opts])
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.exit_code == 2 and len(lines) == 1, r.output
        assert lines[0].startswith("error: ") and needle in lines[0], lines[0]
    assert not (tmp_path / "m.json").exists()
