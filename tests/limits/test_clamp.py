"""``JointLimitModel.project``'s two methods: ``"samples"`` (mean of the nearest stored training
samples, the default for models that store them) and ``"gradient"`` (older model files).

Behaviour (lands inside, leaves valid orientations alone, double cover, batch shapes, dtypes,
devices, model files) and one quality check against the synthetic subject's truth: the samples
method must clamp far more rejected band poses into the truly valid set than the gradient one.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from armtrack.limits import (
    JointLimitModel,
    ModelFileError,
    geodesic_angle,
    quaternion_to_matrix,
    random_quaternion,
)
from armtrack.limits.synth import SyntheticSubject, generate_test_poses

FAST = {"guided": {"steps": 60, "refine_rounds": 0}}
METHODS = ["samples", "gradient"]


@pytest.fixture(scope="module")
def truth() -> SyntheticSubject:
    return SyntheticSubject()


@pytest.fixture(scope="module")
def model(fast_model: JointLimitModel) -> JointLimitModel:
    return fast_model


@pytest.fixture(scope="module")
def probes(model: JointLimitModel) -> dict[str, torch.Tensor]:
    """Uniform orientations: a mixed batch, and some clearly outside the model."""
    q = random_quaternion(20000, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    outside = q[model.level(q) < -0.5][:200]
    assert len(outside) >= 100, "the fixture model has too few outside probes"
    return {"mixed": q[:2000], "outside": outside}


def _max_diff(a: torch.Tensor, b: torch.Tensor) -> str:
    d = (a.double() - b.double()).abs()
    i = int(torch.argmax(d.reshape(-1)))
    return f"worst difference {float(d.reshape(-1)[i]):.3g} at flat index {i}"


def _without_samples(model: JointLimitModel, tmp_path: Path) -> Path:
    d = json.loads(json.dumps(model.to_dict(), default=str))
    del d["clamp_samples"]
    p = tmp_path / "old.json"
    p.write_text(json.dumps(d))
    return p


# --------------------------------------------------------------------------------- the contract


def test_fit_stores_only_the_shell_near_the_boundary(model: JointLimitModel) -> None:
    s = model.clamp_samples
    assert s is not None and s.dtype == torch.float64 and s.ndim == 2 and s.shape[1] == 3
    assert 50 <= s.shape[0] < 3000, f"stored {s.shape[0]} of 3000 samples"
    depth = torch.rad2deg(model.blobs.level(s) / model.boundary_scale)
    assert float(depth.max()) <= 10.0 + 1e-3, f"deepest stored sample {float(depth.max()):.3f}°"
    assert torch.equal(s, torch.round(s * 1e6) / 1e6), "samples are rounded to 1e-6"
    assert model.fit_report["clamp_samples"] == s.shape[0]


def test_fit_with_negative_shell_stores_none(truth: SyntheticSubject) -> None:
    q = truth.sample_valid(600, torch.Generator().manual_seed(5))
    m = JointLimitModel.fit(q, {**FAST, "clamp_shell_deg": -1.0})
    assert m.clamp_samples is None and "clamp_samples" not in m.to_dict()
    probe = random_quaternion(50, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    assert torch.equal(m.project(probe), m.project(probe, method="gradient"))


def test_default_method_is_samples_when_stored(
    model: JointLimitModel, probes: dict[str, torch.Tensor]
) -> None:
    q = probes["outside"]
    p = model.project(q)
    assert torch.equal(p, model.project(q, method="samples"))
    assert not torch.allclose(p, model.project(q, method="gradient"), atol=1e-3)
    # a margin asks for the gradient method
    assert torch.equal(
        model.project(q, margin_deg=1.0), model.project(q, method="gradient", margin_deg=1.0)
    )


@pytest.mark.parametrize("method", METHODS)
def test_project_lands_inside_idempotent_on_hemisphere(
    model: JointLimitModel, probes: dict[str, torch.Tensor], method: str
) -> None:
    q = torch.cat([probes["outside"], -probes["outside"][:20], probes["mixed"]])
    p = model.project(q, method=method)
    inside = model.contains(p)
    assert bool(inside.all()), f"{int((~inside).sum())} of {len(p)} results are outside"
    assert bool(((p * q).sum(-1) >= 0).all())
    assert torch.allclose(torch.linalg.vector_norm(p, dim=-1), torch.ones(len(p), dtype=p.dtype))
    pp = model.project(p, method=method)
    assert torch.equal(pp, p), _max_diff(pp, p)


@pytest.mark.parametrize("method", METHODS)
def test_project_leaves_valid_orientations_unchanged(
    model: JointLimitModel, probes: dict[str, torch.Tensor], method: str
) -> None:
    q = probes["mixed"]
    ins = model.level(q) >= 0
    assert int(ins.sum()) > 20
    p = model.project(q, method=method)
    assert torch.equal(p[ins], q[ins])
    assert not torch.equal(p[~ins], q[~ins])


@pytest.mark.parametrize("method", METHODS)
def test_convention_double_cover(
    model: JointLimitModel, probes: dict[str, torch.Tensor], method: str
) -> None:
    q = probes["mixed"]
    p, pm = model.project(q, method=method), model.project(-q, method=method)
    assert torch.equal(p, -pm), _max_diff(p, -pm)


@pytest.mark.parametrize("k", [1, 5])
def test_samples_neighbours_are_nearest_in_geodesic_angle(
    model: JointLimitModel, probes: dict[str, torch.Tensor], k: int
) -> None:
    """Where the neighbours' mean is inside the model it is the answer: it must be the mean of
    the k samples with the largest |q·s| (the smallest angles), not the chart's nearest."""
    q = probes["outside"]
    s = model.chart.from_chart(model.clamp_samples)
    dots = q @ s.T
    idx = dots.abs().topk(k, dim=-1).indices
    nb = s[idx] * torch.sign(torch.gather(dots, 1, idx)).unsqueeze(-1)
    want = nb.sum(1) / torch.linalg.vector_norm(nb.sum(1), dim=-1, keepdim=True)
    used = model.contains(want)
    assert int(used.sum()) >= 50, f"only {int(used.sum())} neighbour means inside the model"
    p = model.project(q, k=k)
    assert torch.allclose(p[used], want[used], atol=1e-9), _max_diff(p[used], want[used])
    # the check discriminates: the chart's Euclidean neighbours are other samples for some
    x = model.chart.to_chart(q)
    chart_idx = torch.cdist(x, model.clamp_samples).topk(k, largest=False).indices
    same = (chart_idx.sort(-1).values == idx.sort(-1).values).all(-1)
    assert not bool(same[used].all())


@pytest.mark.parametrize("shape", [(), (7,), (3, 4, 5)], ids=["scalar", "7", "3x4x5"])
def test_batch_shapes_and_dtypes(
    model: JointLimitModel, shape: tuple[int, ...], dtype: torch.dtype
) -> None:
    q = random_quaternion(*shape, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    q = q.to(dtype)
    p = model.project(q)
    assert p.shape == (*shape, 4) and p.dtype == dtype
    assert bool(model.contains(p).all())
    # the same as one flat batch
    flat = model.project(q.reshape(-1, 4))
    assert torch.equal(flat.reshape(p.shape), p)
    # matrices in, quaternions out (the same rotation)
    pr = model.project(quaternion_to_matrix(q))
    assert pr.shape == (*shape, 4) and pr.dtype == dtype
    ang = geodesic_angle(pr.double(), p.double())
    tol = 1e-3 if dtype == torch.float32 else 1e-6
    assert float(ang.max()) < tol if ang.numel() else True


def test_float32_answers_like_float64(
    model: JointLimitModel, probes: dict[str, torch.Tensor]
) -> None:
    q = probes["outside"]
    p64, p32 = model.project(q), model.project(q.float())
    assert p32.dtype == torch.float32 and bool(model.contains(p32).all())
    ang = torch.rad2deg(geodesic_angle(p64, p32.double()))
    # nearly every pose: the same neighbours; a tie broken differently moves a few a little
    assert float(ang.median()) < 1e-3 and float((ang < 0.5).double().mean()) > 0.95


def test_device_matches_cpu(
    model: JointLimitModel, probes: dict[str, torch.Tensor], device: torch.device
) -> None:
    q = probes["outside"]
    p = model.project(q.to(device))
    assert p.device.type == device.type
    assert bool(model.contains(p).all())
    ang = torch.rad2deg(geodesic_angle(p.cpu(), model.project(q)))
    assert float((ang < 1e-4).double().mean()) > 0.95, f"median {float(ang.median()):.3g}°"


def test_k_larger_than_stored_uses_all(model: JointLimitModel) -> None:
    q = random_quaternion(30, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    p = model.project(q, k=10**7)
    assert bool(model.contains(p).all())


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        ({"method": "nearest"}, "method"),
        ({"k": 0}, "k: expected"),
        ({"k": 2.5}, "k: expected"),
        ({"method": "samples", "margin_deg": 2.0}, "margin_deg"),
    ],
)
def test_bad_arguments(model: JointLimitModel, kwargs: dict[str, object], needle: str) -> None:
    q = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    with pytest.raises(ValueError, match=needle):
        model.project(q, **kwargs)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------- model files


def test_file_round_trip_keeps_samples(
    model: JointLimitModel, probes: dict[str, torch.Tensor], tmp_path: Path
) -> None:
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    model.save(a)
    d = json.loads(a.read_text())
    pts = d["clamp_samples"]["points"]
    assert len(pts) == model.clamp_samples.shape[0] and all(len(r) == 3 for r in pts)
    loaded = JointLimitModel.load(a)
    assert loaded.clamp_samples is not None
    assert torch.equal(loaded.clamp_samples, model.clamp_samples)
    loaded.save(b)
    assert a.read_text() == b.read_text()
    q = probes["mixed"]
    for method in METHODS:
        x, y = model.project(q, method=method), loaded.project(q, method=method)
        assert torch.equal(x, y), f"{method}: {_max_diff(x, y)}"


def test_file_without_samples_loads_and_uses_gradient(
    model: JointLimitModel, probes: dict[str, torch.Tensor], tmp_path: Path
) -> None:
    old = JointLimitModel.load(_without_samples(model, tmp_path))
    assert old.clamp_samples is None
    q = probes["mixed"]
    assert torch.equal(old.project(q), model.project(q, method="gradient"))
    with pytest.raises(ValueError, match=r"no clamp samples.*refit"):
        old.project(q, method="samples")


@pytest.mark.parametrize(
    "entry, needle",
    [
        ({"points": [[0.1, 0.2]]}, r"shape \(n, 3\)"),
        ({"points": []}, r"shape \(n, 3\)"),
        ({"points": [[0.1, float("nan"), 0.3]]}, "finite"),
        ({"points": [["a", "b", "c"]]}, "numbers"),
        ([[0.1, 0.2, 0.3]], "'points'"),
        ({"decimals": 6}, "'points'"),
    ],
    ids=["two-columns", "empty", "nan", "strings", "bare-list", "no-points"],
)
def test_corrupt_samples_key(
    model: JointLimitModel, tmp_path: Path, entry: object, needle: str
) -> None:
    d = json.loads(json.dumps(model.to_dict(), default=str))
    d["clamp_samples"] = entry
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(d))
    with pytest.raises(ModelFileError, match=needle) as err:
        JointLimitModel.load(p)
    msg = str(err.value)
    assert str(p) in msg and "clamp_samples" in msg and "refit" in msg and "\n" not in msg


# -------------------------------------------------------------------------------------- quality


def test_samples_clamp_beats_gradient_under_the_truth(
    model: JointLimitModel, truth: SyntheticSubject
) -> None:
    """Among band poses (within 10° outside the true boundary) the model rejects, the fraction
    whose clamp is valid under the truth: the samples method must be far ahead."""
    poses = generate_test_poses(truth, n_uniform=50, n_band=1200, n_inverted=10, n_valid=10)
    band = poses.subset("band")
    q = band.quaternions[~band.label]
    q = q[~model.contains(q)]
    assert len(q) >= 200, f"only {len(q)} rejected band poses"
    success = {
        m: float(truth.contains(model.project(q, method=m)).double().mean()) for m in METHODS
    }
    assert success["samples"] >= 0.9, success
    assert success["samples"] >= success["gradient"] + 0.2, success
