"""Behaviour of ``JointLimitModel``: the double cover, batch shapes and dtypes, matrices, the
penalty's gradient, ``project``, ``distance_deg``, model files, input checks, determinism.

One small model is fitted once per module (a fast guided fit on valid orientations of the
synthetic subject); quality numbers are not tested here, behaviour is.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from armtrack.limits import (
    JointLimitModel,
    ModelFileError,
    axis_angle_to_quaternion,
    geodesic_angle,
    quaternion_to_axis_angle,
    quaternion_to_matrix,
    random_quaternion,
)
from armtrack.limits.synth import SyntheticSubject

FAST = {"guided": {"steps": 60, "refine_rounds": 0}}


def _training(n: int = 3000, seed: int = 0) -> torch.Tensor:
    return SyntheticSubject().sample_valid(n, torch.Generator().manual_seed(seed))


@pytest.fixture(scope="module")
def model() -> JointLimitModel:
    return JointLimitModel.fit(_training(), FAST)


@pytest.fixture(scope="module")
def probes(model: JointLimitModel) -> dict[str, torch.Tensor]:
    """Uniform orientations split into (comfortably) inside and outside the model's valid set."""
    q = random_quaternion(40000, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    g = model.level(q)
    inside, outside = q[g > 0.5][:64], q[g < -0.5][:64]
    assert len(inside) >= 16 and len(outside) >= 16, "the fixture model has no usable probes"
    return {"mixed": q[:500], "inside": inside, "outside": outside}


def _max_diff(a: torch.Tensor, b: torch.Tensor) -> str:
    d = (a.double() - b.double()).abs()
    i = int(torch.argmax(d.reshape(-1)))
    return f"worst difference {float(d.reshape(-1)[i]):.3g} at flat index {i}"


# ------------------------------------------------------------------------------------ double cover


def test_convention_double_cover(model: JointLimitModel, probes: dict[str, torch.Tensor]) -> None:
    q = probes["mixed"]
    for name in ("field", "level", "distance_deg", "penalty"):
        a, b = getattr(model, name)(q), getattr(model, name)(-q)
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-9), f"{name}: {_max_diff(a, b)}"
    assert torch.equal(model.contains(q), model.contains(-q))
    p, pm = model.project(q), model.project(-q)
    assert torch.allclose(p, -pm, atol=1e-9), f"project: {_max_diff(p, -pm)}"


_unit4 = st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
    lambda v: sum(x * x for x in v) > 1e-2
)


@settings(max_examples=25)
@given(v=_unit4)
def test_property_even_in_q_and_project_is_a_clamp(model: JointLimitModel, v: list[float]) -> None:
    """For any orientation: the field is even in q; project lands inside, is idempotent, stays
    on the input's hemisphere and leaves valid orientations alone."""
    q = torch.tensor(v, dtype=torch.float64)
    q = q / torch.linalg.vector_norm(q)
    assert torch.allclose(model.level(q), model.level(-q), rtol=1e-9, atol=1e-9)
    p = model.project(q)
    assert bool(model.contains(p)) and float((p * q).sum()) >= 0.0
    assert torch.equal(model.project(p), p)
    if bool(model.contains(q)):
        assert torch.equal(p, q)


# ------------------------------------------------------------------------ batch shapes and dtypes


@pytest.mark.parametrize("shape", [(), (7,), (3, 4, 5)], ids=["scalar", "7", "3x4x5"])
def test_batch_shapes_and_dtypes(
    model: JointLimitModel, shape: tuple[int, ...], dtype: torch.dtype
) -> None:
    q = random_quaternion(*shape, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    q = q.to(dtype)
    for name in ("field", "level", "distance_deg", "penalty"):
        out = getattr(model, name)(q)
        assert out.shape == shape and out.dtype == dtype, (name, out.shape, out.dtype)
    c = model.contains(q)
    assert c.shape == shape and c.dtype == torch.bool
    p = model.project(q)
    assert p.shape == (*shape, 4) and p.dtype == dtype
    # the same answers as one flat float64 batch (distances compared near the boundary only:
    # deep inside, the Newton path to the boundary differs between dtypes)
    flat = q.reshape(-1, 4).double()
    lev = model.level(flat).reshape(shape)
    sure = lev.abs() > 1e-3
    assert torch.equal(model.contains(flat).reshape(shape)[sure], c[sure])
    assert torch.allclose(model.level(q).double(), lev, rtol=1e-4, atol=1e-4)
    d64, d = model.distance_deg(flat).reshape(shape), model.distance_deg(q).double()
    near = d64.abs() < 20.0
    assert torch.allclose(d[near], d64[near], atol=0.05), _max_diff(d[near], d64[near])


def test_matrices_answer_like_quaternions(
    model: JointLimitModel, probes: dict[str, torch.Tensor]
) -> None:
    q = probes["mixed"][:100].reshape(10, 10, 4)
    r = quaternion_to_matrix(q)
    assert torch.equal(model.contains(r), model.contains(q))
    for name in ("field", "distance_deg", "penalty"):
        a, b = getattr(model, name)(r), getattr(model, name)(q)
        assert torch.allclose(a, b, rtol=1e-7, atol=1e-7), f"{name}: {_max_diff(a, b)}"
    pr, pq = model.project(r), model.project(q)
    same = torch.minimum((pr - pq).abs().amax(-1), (pr + pq).abs().amax(-1))
    assert float(same.max()) < 1e-7


# ------------------------------------------------------------------------------------- penalty


def test_penalty_gradcheck_outside(model: JointLimitModel, probes: dict[str, torch.Tensor]) -> None:
    rv = quaternion_to_axis_angle(probes["outside"][:6]).clone().requires_grad_(True)

    def f(v: torch.Tensor) -> torch.Tensor:
        return model.penalty(axis_angle_to_quaternion(v))

    assert bool((f(rv) > 0).all())
    assert torch.autograd.gradcheck(f, (rv,), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_penalty_zero_with_zero_gradient_inside(
    model: JointLimitModel, probes: dict[str, torch.Tensor]
) -> None:
    rv = quaternion_to_axis_angle(probes["inside"]).clone().requires_grad_(True)
    p = model.penalty(axis_angle_to_quaternion(rv))
    assert bool((p == 0).all())
    (g,) = torch.autograd.grad(p.sum(), rv)
    assert bool((g == 0).all())


def test_penalty_gradient_step_moves_toward_valid_set(
    model: JointLimitModel, probes: dict[str, torch.Tensor]
) -> None:
    q = probes["outside"][:32]
    rv = quaternion_to_axis_angle(q).clone().requires_grad_(True)
    p = model.penalty(axis_angle_to_quaternion(rv))
    (g,) = torch.autograd.grad(p.sum(), rv)
    step = 0.02 * g / torch.linalg.vector_norm(g, dim=-1, keepdim=True).clamp_min(1e-12)
    moved = axis_angle_to_quaternion(rv.detach() - step)
    # a small step against the penalty's gradient raises the level (first order, every probe) ...
    lv0, lv1 = model.level(q), model.level(moved)
    assert bool((lv1 > lv0).all()), _max_diff(lv1, lv0)
    # ... and brings the pose nearer the boundary, where distance_deg (a Newton estimate along
    # the gradient) is reliable; tens of degrees out the nearest boundary point can lie elsewhere
    before = model.distance_deg(q)
    after = model.distance_deg(moved)
    near = before > -45.0
    assert int(near.sum()) >= 8, "too few probes near the boundary"
    assert bool((after > before)[near].all()), _max_diff(after[near], before[near])


# ------------------------------------------------------------------------------------- project


def test_project_lands_inside_idempotent_on_hemisphere(
    model: JointLimitModel, probes: dict[str, torch.Tensor]
) -> None:
    q = torch.cat([probes["outside"], -probes["outside"][:8]])
    p = model.project(q)
    assert bool(model.contains(p).all())
    pp = model.project(p)
    assert torch.equal(pp, p), _max_diff(pp, p)
    assert bool(((p * q).sum(-1) >= 0).all())
    assert torch.allclose(torch.linalg.vector_norm(p, dim=-1), torch.ones(len(p), dtype=p.dtype))


def test_project_leaves_inside_points_unchanged(
    model: JointLimitModel, probes: dict[str, torch.Tensor]
) -> None:
    q = probes["mixed"]
    ins = model.contains(q)
    p = model.project(q)
    assert torch.equal(p[ins], q[ins])
    assert torch.equal(model.project(probes["inside"]), probes["inside"])


# -------------------------------------------------------------------------------- distance_deg


def test_distance_sign_agrees_with_contains(
    model: JointLimitModel, probes: dict[str, torch.Tensor]
) -> None:
    q = probes["mixed"]
    d, c = model.distance_deg(q), model.contains(q)
    assert bool(torch.where(c, d >= 0, d <= 0).all())
    assert bool((model.distance_deg(probes["inside"]) > 0).all())
    assert bool((model.distance_deg(probes["outside"]) < 0).all())


def test_distance_roughly_matches_angle_to_projection(
    model: JointLimitModel, probes: dict[str, torch.Tensor]
) -> None:
    q = probes["outside"]
    d = -model.distance_deg(q)
    moved = torch.rad2deg(geodesic_angle(q, model.project(q, method="gradient", margin_deg=0.0)))
    ratio = (moved / d).median()
    assert 0.5 <= float(ratio) <= 2.0, f"median moved/distance = {float(ratio):.3f}"


# ----------------------------------------------------------------------------------- model files


def test_save_load_round_trip(
    model: JointLimitModel, probes: dict[str, torch.Tensor], tmp_path: Path
) -> None:
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    model.save(a)
    loaded = JointLimitModel.load(a, side="right")
    loaded.save(b)
    assert a.read_text() == b.read_text()
    assert json.loads(a.read_text()) == json.loads(json.dumps(model.to_dict(), default=str))
    q = probes["mixed"]
    for name in ("field", "distance_deg", "penalty", "project"):
        x, y = getattr(model, name)(q), getattr(loaded, name)(q)
        assert torch.equal(x, y), f"{name}: {_max_diff(x, y)}"
    assert torch.equal(model.contains(q), loaded.contains(q))


def _edit(model: JointLimitModel, path: Path, **changes: object) -> Path:
    d = model.to_dict()
    for k, v in changes.items():
        if k == "radius":
            d["field"]["radii"][0] = v
        else:
            d[k] = v
    path.write_text(json.dumps(d, default=str))
    return path


@pytest.mark.parametrize(
    "case, needle",
    [
        ("corrupt", "not valid JSON"),
        ("truncated", "truncated"),
        ("schema", "schema version"),
        ("format", "not an armtrack joint-limit model"),
        ("side", "left side was asked for"),
        ("radius", "radii"),
        ("missing", "not found"),
    ],
)
def test_bad_model_files(model: JointLimitModel, tmp_path: Path, case: str, needle: str) -> None:
    p = tmp_path / "m.json"
    model.save(p)
    side = None
    if case == "corrupt":
        p.write_text("{this is not json")
    elif case == "truncated":
        p.write_text(p.read_text()[: len(p.read_text()) // 2])
    elif case == "schema":
        _edit(model, p, schema_version=99)
    elif case == "format":
        _edit(model, p, format="something/else")
    elif case == "side":
        side = "left"
    elif case == "radius":
        _edit(model, p, radius=-0.1)
    elif case == "missing":
        p = tmp_path / "nope.json"
    with pytest.raises(ModelFileError, match=needle) as err:
        JointLimitModel.load(p, side=side)
    assert str(p) in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize(
    "case, needle",
    [
        (
            "wrong format",
            r"format: expected 'armtrack\.limits/joint-limit-model', got 'something/else'",
        ),
        ("missing format", r"missing format; expected 'armtrack\.limits/joint-limit-model'"),
        ("not an object", r"expected a JSON object .* got a JSON list"),
        ("unknown schema", r"schema version 99 is not supported .*refit the model .*upgrade"),
        ("corrupt", r"not valid JSON .*refit it"),
    ],
)
def test_model_file_messages_name_the_problem_and_the_fix(
    model: JointLimitModel, tmp_path: Path, case: str, needle: str
) -> None:
    """Regression: a wrong ``format`` value was reported as "missing format"."""
    p = tmp_path / "m.json"
    d = model.to_dict()
    if case == "wrong format":
        d["format"] = "something/else"
    elif case == "missing format":
        del d["format"]
    elif case == "unknown schema":
        d["schema_version"] = 99
    text = json.dumps([d] if case == "not an object" else d, default=str)
    p.write_text("{not json" if case == "corrupt" else text)
    with pytest.raises(ModelFileError, match=needle) as err:
        JointLimitModel.load(p)
    msg = str(err.value)
    assert msg.startswith(f"{p}: ") and "\n" not in msg
    if case == "wrong format":
        assert "missing" not in msg, msg


def test_save_is_atomic(
    model: JointLimitModel, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import armtrack.limits.model_file as lm

    p = tmp_path / "m.json"
    model.save(p)
    before = p.read_bytes()

    def boom(*args: object, **kwargs: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(lm.json, "dump", boom)
    monkeypatch.setattr(lm.json, "dumps", boom)
    with pytest.raises(OSError, match="disk full"):
        model.save(p)
    with pytest.raises(OSError, match="disk full"):
        model.save(tmp_path / "new.json")
    assert p.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["m.json"]


# ---------------------------------------------------------------------------------- input checks


@pytest.mark.parametrize(
    "bad, exc, needle",
    [
        (torch.tensor([1, 0, 0, 0]), TypeError, "float"),
        (torch.tensor([float("nan"), 0.0, 0.0, 1.0]), ValueError, "finite|NaN"),
        (torch.tensor([1.0, 0.0, 0.0]), ValueError, "shape"),
        (torch.tensor([2.0, 0.0, 0.0, 0.0]), ValueError, "unit|normalise"),
        (torch.zeros(4), ValueError, "zero"),
    ],
    ids=["integer", "nan", "shape", "non-unit", "zero"],
)
def test_bad_inputs(model: JointLimitModel, bad: torch.Tensor, exc: type, needle: str) -> None:
    for name in ("contains", "field", "distance_deg", "penalty", "project"):
        with pytest.raises(exc, match=needle):
            getattr(model, name)(bad)


def test_fit_refuses_fewer_than_50() -> None:
    with pytest.raises(ValueError, match="at least 50"):
        JointLimitModel.fit(_training(49), FAST)


# --------------------------------------------------------------------------- determinism, methods


def test_fit_is_deterministic(model: JointLimitModel) -> None:
    again = JointLimitModel.fit(_training(), FAST)
    assert torch.equal(again.blobs.centres, model.blobs.centres)
    assert torch.equal(again.blobs.radii, model.blobs.radii)


@pytest.mark.parametrize("method", ["paper", "guided"])
def test_both_methods_fit_and_answer(method: str) -> None:
    q = _training(1500, seed=3)
    cfg = {
        "method": method,
        **FAST,
        "paper": {"n_sectors": 150, "steps_per_round": 60, "final_steps": 80},
    }
    m = JointLimitModel.fit(q, cfg)
    assert m.method == method and m.blobs.n_primitives >= 1
    probe = random_quaternion(50, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    assert m.contains(probe).shape == (50,)
    assert bool(m.contains(m.project(probe)).all())
    assert bool(m.contains(q).double().mean() > 0.5)
