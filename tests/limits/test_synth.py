"""The synthetic ground truth: conventions, membership, sampling, trials, test poses, files."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from armtrack.config import ConfigError, load_config, save_config
from armtrack.limits.frames import REST_ROTATION, frames_from_markers, thorax_frame
from armtrack.limits.rotations import (
    geodesic_angle,
    quaternion_multiply,
    quaternion_to_matrix,
    random_quaternion,
)
from armtrack.limits.synth import (
    THORAX_MARKER_POSITIONS_MM,
    SubjectROM,
    SyntheticSubject,
    compose_swing_twist,
    decompose_swing_twist,
    generate_test_poses,
    generate_trials,
    load_synthetic_subject,
    write_synthetic_subject,
)
from armtrack.limits.synth.trials import FOREARM_MM, UPPER_ARM_MM

REPO_CONFIG = "configs/subjects/default.yaml"


@pytest.fixture(scope="module")
def subject() -> SyntheticSubject:
    return SyntheticSubject()


def _t(*v: float) -> torch.Tensor:
    return torch.tensor(v, dtype=torch.float64)


def _circ_diff_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a - b + 180.0, 360.0) - 180.0


# ----- conventions ---------------------------------------------------------------------------
def test_convention_rest_is_zero_swing_zero_twist() -> None:
    th, _, tw = decompose_swing_twist(REST_ROTATION)
    assert abs(float(th)) < 1e-12 and abs(float(tw)) < 1e-12
    q = compose_swing_twist(_t(0.0), _t(0.0), _t(0.0))
    assert torch.allclose(quaternion_to_matrix(q), REST_ROTATION, atol=1e-12)


@pytest.mark.parametrize(
    ("plane", "direction"),
    [(0.0, (0, 0, 1)), (90.0, (1, 0, 0)), (-90.0, (-1, 0, 0)), (180.0, (0, 0, -1))],
)
def test_convention_plane_of_elevation(plane: float, direction: tuple[int, int, int]) -> None:
    """φ = 0 abduction (+Z), +90 flexion (+X), −90 extension, 180 cross-body; d = R[:, 0]."""
    r = quaternion_to_matrix(compose_swing_twist(_t(90.0), _t(plane), _t(0.0)))
    assert torch.allclose(r[..., :, 0], _t(*direction), atol=1e-12)


def test_convention_external_rotation_is_positive_twist() -> None:
    """At rest, τ > 0 turns the forearm (β = 90°: R (0, 0, −1)) from forward (+X) toward lateral (+Z)."""
    r = quaternion_to_matrix(compose_swing_twist(_t(0.0), _t(0.0), _t(30.0)))
    fore = r @ _t(0.0, 0.0, -1.0)
    assert torch.allclose(
        fore, _t(math.cos(math.radians(30)), 0.0, math.sin(math.radians(30))), atol=1e-12
    )


def test_convention_twist_at_90_abduction_is_clinical_rotation() -> None:
    """At 90° abduction τ = 0 has the forearm forward; external rotation lifts it (+Y)."""
    r0 = quaternion_to_matrix(compose_swing_twist(_t(90.0), _t(0.0), _t(0.0)))
    r1 = quaternion_to_matrix(compose_swing_twist(_t(90.0), _t(0.0), _t(90.0)))
    assert torch.allclose(r0 @ _t(0, 0, -1.0), _t(1.0, 0, 0), atol=1e-12)
    assert torch.allclose(r1 @ _t(0, 0, -1.0), _t(0, 1.0, 0), atol=1e-12)


@given(st.floats(0.0, 175.0), st.floats(-179.99, 180.0), st.floats(-179.0, 179.0))
def test_swing_twist_round_trip(elev: float, plane: float, twist: float) -> None:
    q = compose_swing_twist(_t(elev), _t(plane), _t(twist))
    th, ph, tw = decompose_swing_twist(q)
    assert abs(float(th) - elev) < 1e-7
    if elev > 1e-3:
        assert abs(float(_circ_diff_deg(ph, _t(plane)))) < 1e-6
    assert abs(float(_circ_diff_deg(tw, _t(twist)))) < 1e-6
    # the same from -q and from the matrix
    for alt in (-q, quaternion_to_matrix(q)):
        th2, _, tw2 = decompose_swing_twist(alt)
        assert abs(float(th2) - float(th)) < 1e-9 and abs(float(_circ_diff_deg(tw2, tw))) < 1e-6


def test_decomposition_finite_near_overhead_singularity() -> None:
    q = compose_swing_twist(
        _t(180.0, 179.9999, 180.0 - 1e-12), _t(0.0, 30.0, -70.0), _t(10.0, 0.0, 50.0)
    )
    out = decompose_swing_twist(q)
    assert all(bool(torch.isfinite(v).all()) for v in out)
    subject = SyntheticSubject()
    assert not bool(subject.contains(q).any())
    assert bool(torch.isfinite(subject.margin_deg(q)).all())


# ----- the valid set -------------------------------------------------------------------------
@pytest.mark.parametrize("shape", [(), (7,), (3, 4, 5)])
def test_contains_double_cover_and_shapes(
    subject: SyntheticSubject, shape: tuple[int, ...]
) -> None:
    q = random_quaternion(*shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    a = subject.contains(q)
    assert a.shape == shape and a.dtype == torch.bool
    assert torch.equal(a, subject.contains(-q))
    assert torch.equal(a, subject.contains(quaternion_to_matrix(q)))
    assert torch.allclose(subject.margin_deg(q), subject.margin_deg(-q))


def test_calibration_matches_published_ranges(subject: SyntheticSubject) -> None:
    def rng(elev: float, plane: float = 0.0) -> tuple[float, float]:
        lo, hi = subject.twist_limits_deg(_t(elev), _t(plane))
        return -float(lo), float(hi)  # (internal, external)

    ir, er = rng(0.0)
    assert 77 <= er <= 90 and 65 <= ir <= 75
    ir, er = rng(90.0)
    assert 95 <= er <= 105 and 50 <= ir <= 60 and 143 <= ir + er <= 155
    ir, er = rng(170.0)
    assert 60 <= ir + er <= 78
    tmax = {p: float(subject.elevation_max_deg(_t(p))) for p in (0.0, 90.0, -90.0, 180.0)}
    assert 165 <= tmax[0.0] <= 175 and 160 <= tmax[90.0] <= 175
    assert 50 <= tmax[-90.0] <= 70 and 35 <= tmax[180.0] <= 55
    # the twist interval is narrower than 180° everywhere
    th, ph = torch.meshgrid(
        torch.linspace(0, 180, 91, dtype=torch.float64),
        torch.linspace(-180, 180, 73, dtype=torch.float64),
        indexing="ij",
    )
    lo, hi = subject.twist_limits_deg(th, ph)
    assert float((hi - lo).max()) < 180.0 and float(hi.max()) < 180 and float(lo.min()) > -180


def test_margin_sign_matches_contains(subject: SyntheticSubject) -> None:
    q = random_quaternion(5000, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    assert torch.equal(subject.margin_deg(q) >= 0, subject.contains(q))


def test_sample_valid_is_valid_and_seeded(subject: SyntheticSubject) -> None:
    a = subject.sample_valid(3000, torch.Generator().manual_seed(3))
    b = subject.sample_valid(3000, torch.Generator().manual_seed(3))
    assert a.shape == (3000, 4) and torch.equal(a, b)
    assert bool(subject.contains(a).all())


def test_sample_valid_is_uniform_over_the_valid_set(subject: SyntheticSubject) -> None:
    """Haar-uniform on the valid set: the share with the arm below horizontal agrees with the
    share among the valid ones of uniform SO(3) samples."""
    g = torch.Generator().manual_seed(4)
    v = subject.sample_valid(4000, g)
    u = random_quaternion(20000, generator=g, dtype=torch.float64)
    u = u[subject.contains(u)]
    frac_v = float((decompose_swing_twist(v)[0] < 90).double().mean())
    frac_u = float((decompose_swing_twist(u)[0] < 90).double().mean())
    assert abs(frac_v - frac_u) < 0.04


def test_nearest_valid_angle(subject: SyntheticSubject) -> None:
    g = torch.Generator().manual_seed(5)
    q = random_quaternion(400, generator=g, dtype=torch.float64)
    near = subject.nearest_valid_angle_rad(q)
    inside = subject.contains(q)
    assert torch.equal(near[inside], torch.zeros_like(near[inside]))
    bad = q[~inside]
    p = subject.project(bad)
    assert bool(subject.contains(p).all()), "the nearest valid orientation must be valid"
    assert torch.allclose(geodesic_angle(bad, p), near[~inside], atol=1e-9)
    # accuracy: no valid orientation near the answer is closer than it by more than 0.5°
    local = quaternion_multiply(p[:, None, :], _small_rotations(64, math.radians(3.0), g)[None])
    ok = subject.contains(local)
    d = geodesic_angle(bad[:, None, :], local)
    d = torch.where(ok, d, torch.full_like(d, math.inf)).amin(-1)
    worst = float(torch.rad2deg(near[~inside] - d).max())
    assert worst < 0.5, f"a valid orientation {worst:.3f}° closer than the reported nearest exists"
    # the signed distance agrees
    sd = subject.boundary_distance_deg(q)
    assert torch.equal(sd > 0, inside)
    assert torch.allclose(-sd[~inside], torch.rad2deg(near[~inside]), atol=1e-9)


def _small_rotations(n: int, max_angle: float, g: torch.Generator) -> torch.Tensor:
    axis = torch.randn(n, 3, generator=g, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    ang = max_angle * torch.rand(n, generator=g, dtype=torch.float64)
    return torch.cat([torch.cos(ang / 2)[:, None], torch.sin(ang / 2)[:, None] * axis], dim=-1)


# ----- configs ---------------------------------------------------------------------------------
def test_default_yaml_is_the_default_subject(tmp_path) -> None:
    from tests.conftest import REPO

    rom = load_config(SubjectROM, REPO / REPO_CONFIG)
    assert rom == SubjectROM()
    save_config(rom, tmp_path / "s.yaml")
    assert load_config(SubjectROM, tmp_path / "s.yaml") == rom


@pytest.mark.parametrize(
    "bad", [{"twist_half_side_deg": 95.0}, {"elevation_max_flexion_deg": 200.0}, {"unknown_key": 1}]
)
def test_rom_rejects_impossible_subjects(bad: dict) -> None:
    with pytest.raises(ConfigError):
        load_config(SubjectROM, bad)


def test_perturbed_subjects() -> None:
    rom = SubjectROM()
    a, b, c = rom.perturbed(1), rom.perturbed(1), rom.perturbed(2)
    assert a == b and a != c and a != rom
    assert rom.perturbed(7, scale=0.0).elevation_max_flexion_deg == rom.elevation_max_flexion_deg
    diffs = [
        abs(getattr(a, k) - getattr(rom, k))
        for k in ("elevation_max_flexion_deg", "twist_half_side_deg")
    ]
    assert max(diffs) < 25.0
    with pytest.raises(ValueError, match="scale"):
        rom.perturbed(1, scale=-1.0)


# ----- trials ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def clean_trials(subject: SyntheticSubject):
    return generate_trials(subject, n_frames=3000, noise_mm=0.0, seed=0)


def test_thorax_markers_give_the_thorax_axes() -> None:
    m = {
        k: torch.tensor(THORAX_MARKER_POSITIONS_MM[k], dtype=torch.float64)
        for k in ("IJ", "PX", "C7", "T8")
    }
    assert torch.allclose(
        thorax_frame(m["IJ"], m["PX"], m["C7"], m["T8"]),
        torch.eye(3, dtype=torch.float64),
        atol=1e-12,
    )


def test_trials_markers_recover_true_rotations(clean_trials) -> None:
    """Noise-free markers → frames_from_markers → the true rotations (ties truth to the frame convention)."""
    f = frames_from_markers(clean_trials.markers_clean)
    i = f.frame_index.numpy()
    assert len(i) > 0.95 * clean_trials.n_frames
    err = np.abs(f.rotations.numpy() - clean_trials.rotations[i]).max()
    assert err < 1e-6, f"rotation error {err:.3g}"
    flex = f.elbow_flexion_deg.numpy()
    assert np.allclose(flex, clean_trials.elbow_flexion_deg, atol=1e-6)


def test_trials_are_inside_the_truth(subject: SyntheticSubject, clean_trials) -> None:
    q = torch.as_tensor(clean_trials.quaternions)
    assert bool(subject.contains(q).all())
    margin = subject.margin_deg(q).numpy()
    # circumduction reaches the elevation limit, the sweeps the twist limits
    assert np.percentile(margin, 5) < 3.0


def test_trials_contents(clean_trials) -> None:
    t = generate_trials(SyntheticSubject(), n_frames=3000, noise_mm=1.5, seed=0)
    assert np.array_equal(
        np.isnan(t.markers["shoulder"]).any(-1), np.isnan(t.markers["shoulder"]).all(-1)
    )
    n_missing = sum(int(np.isnan(v).any(-1).sum()) for v in t.markers.values())
    assert 1 <= n_missing <= 0.01 * t.n_frames
    straight = t.elbow_flexion_deg < 15
    assert 0.01 <= straight.mean() <= 0.03
    assert t.elbow_flexion_deg[~straight].min() >= 30 and t.elbow_flexion_deg.max() <= 140
    assert {int(p) for p in np.unique(t.part)} == {0, 1, 2}
    seg = np.linalg.norm(t.markers_clean["elbow"] - t.markers_clean["shoulder"], axis=-1)
    assert np.allclose(seg, UPPER_ARM_MM)
    seg = np.linalg.norm(t.markers_clean["wrist"] - t.markers_clean["elbow"], axis=-1)
    assert np.allclose(seg, FOREARM_MM)
    noise = t.markers["IJ"] - t.markers_clean["IJ"]
    assert 1.3 < np.nanstd(noise) < 1.7


def test_trials_deterministic(subject: SyntheticSubject) -> None:
    a = generate_trials(subject, n_frames=500, seed=3)
    b = generate_trials(subject, n_frames=500, seed=3)
    c = generate_trials(subject, n_frames=500, seed=4)
    for k in a.markers:
        np.testing.assert_array_equal(a.markers[k], b.markers[k])
    assert not np.array_equal(a.quaternions, c.quaternions)


# ----- test poses and files --------------------------------------------------------------------
@pytest.fixture(scope="module")
def poses(subject: SyntheticSubject):
    return generate_test_poses(
        subject, seed=0, n_uniform=3000, n_band=600, n_inverted=300, n_valid=300
    )


def test_test_poses_sets(subject: SyntheticSubject, poses) -> None:
    assert poses.quaternions.shape == (4200, 4) and poses.quaternions.dtype == torch.float64
    assert torch.equal(poses.label, subject.contains(poses.quaternions))
    assert not bool(poses.subset("inverted").label.any()), (
        "turned 180° about the humerus must be invalid"
    )
    assert bool(poses.subset("valid").label.all())
    band = poses.subset("band")
    d = band.signed_distance_deg
    assert float(d.abs().max()) <= 20.0
    assert torch.equal(d > 0, band.label) and float(band.label.double().mean()) == 0.5
    # the stored distance is the true geodesic one
    assert torch.allclose(subject.boundary_distance_deg(band.quaternions[:50]), d[:50], atol=1e-9)
    assert bool(torch.isnan(poses.subset("uniform").signed_distance_deg).all())


def test_write_and_load_subject_deterministic(tmp_path) -> None:
    kw = {"n_frames": 400, "n_uniform": 500, "n_band": 60, "n_inverted": 30, "n_valid": 30}
    a = write_synthetic_subject(tmp_path / "a", seed=1, **kw)
    b = write_synthetic_subject(tmp_path / "b", seed=1, **kw)
    names = sorted(p.name for p in a.iterdir())
    assert names == [
        "README.txt",
        "subject.yaml",
        "test_poses.npz",
        "trials.csv",
        "trials_truth.npz",
    ]
    for n in names:
        assert (a / n).read_bytes() == (b / n).read_bytes(), f"{n} differs between two runs"
    loaded = load_synthetic_subject(a)
    assert loaded.subject.rom == SubjectROM()
    assert len(loaded.test_poses) == 620
    from armtrack.limits.io import read_markers_csv

    md = read_markers_csv(loaded.trials_csv)
    f = frames_from_markers(md.markers)
    i = f.frame_index.numpy()
    err = torch.rad2deg(
        geodesic_angle(f.quaternions, torch.as_tensor(loaded.truth["quaternion"][i]))
    )
    assert float(err.median()) < 3.0  # 1.5 mm marker noise
    with pytest.raises(FileNotFoundError, match=r"subject\.yaml"):
        load_synthetic_subject(tmp_path / "missing")


@pytest.mark.parametrize(
    "module", ["armtrack.limits.synth", "armtrack.limits.baselines", "armtrack.limits.evaluate"]
)
def test_public_names_exist(module: str) -> None:
    import importlib

    mod = importlib.import_module(module)
    missing = [n for n in mod.__all__ if not hasattr(mod, n)]
    assert not missing, f"{module}.__all__ names missing: {missing}"
