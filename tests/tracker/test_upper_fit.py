"""The per-frame upper-body fit: recovery from a perturbed start, the priors' switch, the gradient
against finite differences, the shoulder prior pulling a start back inside, batches, bad input."""

from __future__ import annotations

import math

import pytest
import torch

from armtrack.errors import InputError
from armtrack.limits import JointLimitModel
from armtrack.limits.rotations import (
    axis_angle_to_quaternion,
    compose_swing_twist,
    quaternion_multiply,
)
from armtrack.limits.synth import SyntheticSubject
from armtrack.tracker.fitting.upper_body import UpperBodySizes, as_size_tensor
from armtrack.tracker.fitting.upper_fit import (
    TERM_NAMES,
    UpperFitConfig,
    _Objective,
    evaluate_upper_body,
    fit_upper_body,
)
from armtrack.tracker.fitting.upper_kinematics import (
    UpperBodyParams,
    forward_upper_body,
    pack_params,
    unpack_params,
)
from armtrack.tracker.fitting.upper_metrics import UpperBodyTrack, upper_body_metrics
from armtrack.tracker.fitting.upper_surface import surface_samples

F64 = torch.float64
SIZES = UpperBodySizes()


@pytest.fixture(scope="module")
def model() -> JointLimitModel:
    """A quick right-shoulder model of the default synthetic subject (seconds)."""
    q = SyntheticSubject().sample_valid(3000, torch.Generator().manual_seed(0))
    return JointLimitModel.fit(q, {"guided": {"steps": 60, "refine_rounds": 0}})


def true_params(dtype: torch.dtype = F64) -> UpperBodyParams:
    q = compose_swing_twist(
        torch.tensor([40.0, 70.0], dtype=F64),
        torch.tensor([30.0, 80.0], dtype=F64),
        torch.tensor([10.0, -20.0], dtype=F64),
    )
    p = UpperBodyParams(
        torch.tensor([0.1, 0.3, -0.05], dtype=F64),
        torch.tensor([100.0, 1300.0, 2000.0], dtype=F64),
        q,
        torch.deg2rad(torch.tensor([70.0, 40.0], dtype=F64)),
        torch.deg2rad(torch.tensor([20.0, -30.0], dtype=F64)),
    )
    return cast(p, dtype)


def cast(p: UpperBodyParams, dtype: torch.dtype) -> UpperBodyParams:
    return UpperBodyParams(
        *(
            t.to(dtype)
            for t in (
                p.thorax_rotvec,
                p.thorax_translation_mm,
                p.shoulder_q,
                p.elbow_rad,
                p.pronation_rad,
            )
        )
    )


def cloud(p: UpperBodyParams, n: int = 2000, noise_mm: float = 2.0, seed: int = 0) -> torch.Tensor:
    """Exposed samples of the model's own surface at ``p``, ``n`` of them, with Gaussian noise."""
    g = torch.Generator().manual_seed(seed)
    ss = surface_samples(forward_upper_body(p, SIZES), 10)
    pts = ss.points_mm[ss.exposed]
    pts = pts[torch.randperm(pts.shape[0], generator=g)[:n]]
    return pts + noise_mm * torch.randn(pts.shape, generator=g, dtype=pts.dtype)


def perturbed(
    p: UpperBodyParams, seed: int, mm: float = 30.0, deg: float = 15.0
) -> UpperBodyParams:
    g = torch.Generator().manual_seed(seed)
    x = pack_params(p, p.shoulder_q)
    d = torch.randn(16, generator=g, dtype=F64)
    d[:3] *= math.radians(deg) / math.sqrt(3)
    d[3:6] *= mm / math.sqrt(3)
    d[6:] *= math.radians(deg)
    return unpack_params(x + d.to(x), p.shoulder_q)


def mpjpe(fit_joints: torch.Tensor, p: UpperBodyParams) -> float:
    truth = forward_upper_body(p, SIZES).joints_mm
    m = upper_body_metrics(
        UpperBodyTrack(joints_mm=fit_joints.detach().double().reshape(1, 6, 3).numpy()),
        UpperBodyTrack(joints_mm=truth.detach().double().reshape(1, 6, 3).numpy()),
    )
    return float(m["mpjpe_mm"]["mean"])


@pytest.mark.parametrize("use_limits", [True, False])
def test_recovers_pose_from_perturbed_start(model: JointLimitModel, use_limits: bool) -> None:
    p = true_params()
    pts = cloud(p)
    start = perturbed(p, seed=1)
    assert mpjpe(forward_upper_body(start, SIZES).joints_mm, p) > 20.0
    res = fit_upper_body(pts, start, SIZES, model, UpperFitConfig(use_limits=use_limits))
    assert res.status[0] in ("converged", "max_iter")
    assert mpjpe(res.pose.joints_mm[0], p) < 5.0
    assert float(res.objective[0]) < 0.1


def test_float32_fit() -> None:
    p = true_params()
    pts = cloud(p).float()
    res = fit_upper_body(
        pts,
        cast(perturbed(p, seed=2), torch.float32),
        SIZES,
        None,
        UpperFitConfig(use_limits=False),
    )
    assert res.params.thorax_rotvec.dtype == torch.float32
    assert res.objective.dtype == torch.float32
    assert mpjpe(res.pose.joints_mm[0], p) < 5.0


def test_use_limits_false_zeroes_exactly_the_priors(model: JointLimitModel) -> None:
    p = true_params()
    # a start outside every prior: elbow and pronation beyond their ranges
    start = UpperBodyParams(
        p.thorax_rotvec,
        p.thorax_translation_mm,
        p.shoulder_q,
        torch.tensor([-0.5, 3.0], dtype=F64),
        torch.tensor([2.5, -2.5], dtype=F64),
    )
    pts = cloud(p, n=300)
    off = fit_upper_body(pts, start, SIZES, model, UpperFitConfig(use_limits=False, max_iter=2))
    on = fit_upper_body(pts, start, SIZES, model, UpperFitConfig(max_iter=1))
    for k in ("shoulder", "elbow", "pronation"):
        assert torch.equal(off.terms[k], torch.zeros(1, dtype=F64))
    assert float(on.terms["elbow"][0]) > 0 and float(on.terms["pronation"][0]) > 0
    assert torch.equal(off.objective, off.terms["data"] + off.terms["model_to_data"])
    assert set(off.terms) == set(TERM_NAMES)


@pytest.mark.parametrize("method", ["rigid", "differences", "forward_ad"])
def test_gradient_matches_finite_differences(model: JointLimitModel, method: str) -> None:
    p = true_params()
    pts = cloud(p, n=400)
    # a start where every term is active: the shoulder outside the model, elbow and pronation out
    bad_q = quaternion_multiply(
        p.shoulder_q, axis_angle_to_quaternion(torch.tensor([2.2, 0.0, 0.0], dtype=F64))
    )
    start = UpperBodyParams(
        p.thorax_rotvec + 0.05,
        p.thorax_translation_mm + 10.0,
        bad_q,
        torch.tensor([-0.3, 2.9], dtype=F64),
        torch.tensor([1.9, -1.8], dtype=F64),
    )[None]
    cfg = UpperFitConfig(jacobian=method)
    obj = _Objective(pts, as_size_tensor(SIZES), model, cfg, None)
    ref = start.shoulder_q
    x = pack_params(start, ref)
    g, _, assoc, cur, _ = obj.normal_equations(x, ref, method)
    assert torch.allclose(cur, sum(obj.evaluate(x, ref, assoc).values()))
    terms = obj.evaluate(x, ref, assoc)
    assert all(float(terms[k][0]) > 0 for k in TERM_NAMES)

    def f(xx: torch.Tensor) -> float:
        return float(sum(obj.evaluate(xx, ref, assoc).values())[0])

    h = 1e-5
    fd = torch.tensor(
        [(f(x + h * e) - f(x - h * e)) / (2 * h) for e in torch.eye(16, dtype=F64)], dtype=F64
    )
    assert torch.allclose(g[0], fd, rtol=1e-3, atol=1e-6 * float(fd.abs().max())), (g[0], fd)


def _outside(model: object, q: torch.Tensor) -> torch.Tensor:
    """``q`` twisted about the upper arm until 15° past the prior's boundary."""
    for deg in range(5, 180, 5):
        t = quaternion_multiply(
            q, axis_angle_to_quaternion(torch.tensor([math.radians(deg), 0.0, 0.0], dtype=F64))
        )
        if not bool(model.contains(t)):
            return quaternion_multiply(
                t, axis_angle_to_quaternion(torch.tensor([math.radians(15.0), 0.0, 0.0], dtype=F64))
            )
    raise AssertionError("no twist leaves the model")


def test_shoulder_prior_pulls_start_back_inside(model: JointLimitModel) -> None:
    p = true_params()
    assert bool(model.contains(p.shoulder_q).all())
    bad = torch.stack([_outside(model, p.shoulder_q[k]) for k in range(2)])
    assert not bool(model.contains(bad).any())
    start = UpperBodyParams(
        p.thorax_rotvec, p.thorax_translation_mm, bad, p.elbow_rad, p.pronation_rad
    )
    # the priors alone: no data weight, so only the joint-limit field can move the shoulders
    cfg = UpperFitConfig(data_weight=0.0, model_to_data_weight=0.0)
    res = fit_upper_body(cloud(p, n=200), start, SIZES, model, cfg)
    assert float(res.terms["shoulder"][0]) < 1e-4
    # back to the boundary from 10–15° outside (the penalty vanishes there, so it stops at it)
    assert bool((model.distance_deg(bad) < -5.0).all())
    assert bool((model.distance_deg(res.params.shoulder_q[0]) > -1.0).all())


def test_batch_of_starts_matches_single_fits() -> None:
    p = true_params()
    pts = cloud(p, n=500)
    starts = [perturbed(p, seed=s, mm=15.0, deg=8.0) for s in (3, 4)]
    cfg = UpperFitConfig(use_limits=False, max_iter=8)
    x = torch.stack([pack_params(s, p.shoulder_q) for s in starts])
    batch = fit_upper_body(pts, x, SIZES, None, cfg, reference_q=p.shoulder_q)
    assert batch.objective.shape == (2,) and len(batch.status) == 2
    for i, s in enumerate(starts):
        one = fit_upper_body(pts, s, SIZES, None, cfg)
        assert torch.allclose(one.pose.joints_mm[0], batch.pose.joints_mm[i], atol=1e-6)
    assert batch.best in (0, 1)


def test_bad_inputs(model: JointLimitModel) -> None:
    p = true_params()
    pts = cloud(p, n=100)
    off = UpperFitConfig(use_limits=False)
    nan = pts.clone()
    nan[3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        fit_upper_body(nan, p, SIZES, None, off)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        fit_upper_body(pts[:, :2], p, SIZES, None, off)
    with pytest.raises(ValueError, match="16"):
        fit_upper_body(pts, torch.zeros(15, dtype=F64), SIZES, None, off)
    with pytest.raises(InputError, match="use_limits"):
        fit_upper_body(pts, p, SIZES, None, UpperFitConfig())
    left = JointLimitModel(model.blobs, model.chart, side="left")
    with pytest.raises(InputError, match="right-shoulder"):
        fit_upper_body(pts, p, SIZES, left, UpperFitConfig())
    hip = JointLimitModel(model.blobs, model.chart, joint="hip")
    with pytest.raises(InputError, match="shoulder model"):
        fit_upper_body(pts, p, SIZES, hip, UpperFitConfig())
    with pytest.raises(TypeError, match="JointLimitModel"):
        fit_upper_body(pts, p, SIZES, object(), UpperFitConfig())  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="min < max"):
        UpperFitConfig(elbow_min_deg=10.0, elbow_max_deg=5.0)


def test_baseline_prior_and_ranges_only(model: JointLimitModel) -> None:
    """Any ShoulderPrior serves the fit (here the swing cone); ``shoulder_prior=False`` keeps the
    elbow and pronation ranges and needs no model."""
    from armtrack.tracker.fitting.shoulder_prior import fit_shoulder_prior

    p = true_params()
    rom = SyntheticSubject().sample_valid(3000, torch.Generator().manual_seed(0))
    cone = fit_shoulder_prior("cone", rom)
    start = UpperBodyParams(
        p.thorax_rotvec,
        p.thorax_translation_mm,
        torch.stack([_outside(cone, p.shoulder_q[0]), p.shoulder_q[1]]),
        torch.tensor([-0.5, 0.7], dtype=F64),
        p.pronation_rad,
    )
    pts = cloud(p, n=300)
    one = UpperFitConfig(max_iter=1)
    # the cone's own penalty is the objective's shoulder term (weight 1), and the fit runs on it
    terms = evaluate_upper_body(pts, start[None], SIZES, cone, one)
    expected = float(cone.penalty(start.shoulder_q).sum())
    assert expected > 0.0 and math.isclose(float(terms["shoulder"][0]), expected, rel_tol=1e-9)
    assert fit_upper_body(pts, start, SIZES, cone, one).status[0] in ("converged", "max_iter")
    ranges = fit_upper_body(
        pts, start, SIZES, None, UpperFitConfig(max_iter=1, shoulder_prior=False)
    )
    assert float(ranges.terms["shoulder"][0]) == 0.0 and float(ranges.terms["elbow"][0]) > 0.0
    with pytest.raises(InputError, match="shoulder_prior=False"):
        fit_upper_body(pts, start, SIZES, None, one)
    with pytest.raises(TypeError, match="ShoulderPrior"):
        fit_upper_body(pts, start, SIZES, object(), one)  # type: ignore[arg-type]


class _Uncertified:
    """The model behind the ShoulderPrior protocol only: it certifies no inside ball, so the
    fit evaluates its field at every trial step. Counts those evaluations."""

    def __init__(self, model: JointLimitModel) -> None:
        self.model, self.calls = model, 0

    def penalty_residual(self, q: torch.Tensor, *, check: bool = True) -> torch.Tensor:
        self.calls += 1
        return self.model.penalty_residual(q, check=check)

    def contains(self, q: torch.Tensor) -> torch.Tensor:
        return self.model.contains(q)

    def project(self, q: torch.Tensor) -> torch.Tensor:
        return self.model.project(q)


def test_certified_trial_steps_skip_the_field_and_change_nothing(
    model: JointLimitModel, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Trial steps that keep both shoulders inside the balls the field certified at the
    linearisation are not evaluated against it (their residual is exactly 0): the fit is the
    same, bit for bit, as with a prior that certifies nothing, with fewer field evaluations."""
    p = true_params()
    pts = cloud(p, n=600)
    starts = UpperBodyParams.stack([perturbed(p, seed=s, deg=8.0) for s in (1, 2, 3)])
    assert bool(model.contains(starts.shoulder_q).all())  # the certificate has balls to give
    cfg = UpperFitConfig(max_iter=8)
    plain = _Uncertified(model)
    want = fit_upper_body(pts, starts, SIZES, plain, cfg)
    calls = {"n": 0}
    real = JointLimitModel.penalty_residual

    def counting(self, q, **kw):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        return real(self, q, **kw)

    monkeypatch.setattr(JointLimitModel, "penalty_residual", counting)
    got = fit_upper_body(pts, starts, SIZES, model, cfg)
    assert 0 < calls["n"] < plain.calls, (calls["n"], plain.calls)
    for name in ("thorax_rotvec", "thorax_translation_mm", "shoulder_q", "elbow_rad"):
        assert torch.equal(getattr(got.params, name), getattr(want.params, name)), name
    assert torch.equal(got.objective, want.objective) and torch.equal(
        got.iterations, want.iterations
    )
