"""The per-frame arm fit: surface distances, the twin ambiguity, the priors, statuses.

Clouds are sampled from the true body surface (:func:`armtrack.tracker.fitting.sequence.synthetic_arm_cloud`), so
these tests need no stereo. The joint-limit model is a short fit of the default synthetic subject,
cached in pytest's cache folder (keyed by the limits sources), see :func:`limits_model_path`.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from armtrack.config import ConfigError, load_config
from armtrack.limits.rotations import (
    axis_angle_to_quaternion,
    compose_swing_twist,
    quaternion_multiply,
)
from armtrack.tracker.fitting.arm_fit import (
    ArmObjective,
    FitConfig,
    ShoulderPrior,
    fit_arm,
    search_initial_pose,
    select_arm_points,
    surface_distance,
)
from armtrack.tracker.fitting.body import ArmBody
from armtrack.tracker.fitting.kinematics import forward_kinematics
from armtrack.tracker.fitting.objective import retract
from armtrack.tracker.fitting.prior import piecewise_step, secant_update
from armtrack.tracker.fitting.sequence import synthetic_arm_cloud, twist_deg

REPO = Path(__file__).resolve().parents[2]
#: The inverted-arm scene's torso pose (truth.json, every frame).
T_SCENE = np.array(
    [[0.0, 0.0, 1.0, -180.0], [1.0, 0.0, 0.0, 40.0], [0.0, 1.0, 0.0, 50.0], [0.0, 0.0, 0.0, 1.0]]
)
#: Two camera centres of configs/rigs/default.yaml (visibility of the sampled clouds).
VIEWPOINTS = np.array([[1449.5, 1766.6, 350.0], [-531.9, 2065.4, 350.0]])
QUICK_FIT = {"guided": {"steps": 80, "refine_rounds": 1}}


def _limits_key() -> str:
    h = hashlib.sha256()
    for p in sorted((REPO / "limits").rglob("*.py")):
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def limits_model_path(cache_dir: Path) -> Path:
    """A model of the default synthetic subject (short fit), made once per limits/ version."""
    from armtrack.limits.io import read_markers_csv
    from armtrack.limits.model import JointLimitModel
    from armtrack.limits.synth import write_synthetic_subject

    path = cache_dir / f"shoulder_{_limits_key()}.json"
    if not path.is_file():
        d = write_synthetic_subject(
            cache_dir / "subject",
            n_frames=6000,
            n_uniform=1000,
            n_band=1000,
            n_inverted=1000,
            n_valid=1000,
        )
        model = JointLimitModel.fit_markers(read_markers_csv(d / "trials.csv").markers, QUICK_FIT)
        model.save(path)
    return path


def model_cache_dir(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Path:
    """pytest's cache folder (kept between runs), or a temporary one without the cache plugin."""
    cache = getattr(request.config, "cache", None)
    if cache is not None:
        return Path(cache.mkdir("armtrack_limits_model"))
    return tmp_path_factory.mktemp("limits_model")


@pytest.fixture(scope="module")
def model(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    from armtrack.limits.model import JointLimitModel

    path = limits_model_path(model_cache_dir(request, tmp_path_factory))
    return JointLimitModel.load(path, side="right")


@pytest.fixture
def body() -> ArmBody:
    return ArmBody()


def _pose_q(elevation: float, plane: float, twist: float) -> torch.Tensor:
    return compose_swing_twist(torch.tensor(elevation), torch.tensor(plane), torch.tensor(twist))


def _half_turn(q: torch.Tensor) -> torch.Tensor:
    rx = axis_angle_to_quaternion(torch.tensor([math.pi, 0.0, 0.0], dtype=q.dtype))
    return quaternion_multiply(q, rx)


def test_surface_distance_zero_on_capsules(body: ArmBody) -> None:
    q, b = _pose_q(70, 45, -20), math.radians(60)
    pose = forward_kinematics(q, torch.tensor(b, dtype=torch.float64), body, torch.tensor(T_SCENE))
    pts = synthetic_arm_cloud(
        q.numpy(), 60.0, body, T_SCENE, noise_mm=0.0, outlier_fraction=0.0, torso_points=0
    )
    # the capsule parts (not the hand ellipsoid's surface, which the tracker models as a capsule)
    arm = torch.as_tensor(pts[: int(0.8 * 1500)])
    d = surface_distance(arm, pose, body)
    # on a capsule: never outside the union; inside it only where another capsule overlaps
    assert float(d.max()) < 1e-6, f"worst d {float(d.max()):.3g} mm"
    assert float((d.abs() < 1e-6).double().mean()) > 0.85
    axis_pts = pose.elbow_mm[None] + 0.5 * (pose.wrist_mm - pose.elbow_mm)[None]
    assert float(surface_distance(axis_pts, pose, body)) == pytest.approx(-body.forearm.radius_mm)


@pytest.mark.parametrize("hand", ["capsule", "ellipsoid", "none"])
def test_half_turned_solution_fits_the_same_points(body: ArmBody, hand: str) -> None:
    """(R·Rx(π), −β) puts every surface point where (R, β) does: equal data cost."""
    q = _pose_q(75, 45, 30)
    beta = torch.tensor(math.radians(70.0), dtype=torch.float64)
    T = torch.tensor(T_SCENE)
    pts = torch.as_tensor(
        synthetic_arm_cloud(q.numpy(), 70.0, body, T_SCENE, viewpoints_mm=VIEWPOINTS, seed=3)
    )
    cfg = load_config(FitConfig, {"prior": "none", "hand": hand})
    obj = ArmObjective(pts, body, T, cfg)
    true = obj(q[None], beta[None])
    twin = obj(_half_turn(q)[None], -beta[None])
    assert float(twin.data) == pytest.approx(float(true.data), rel=1e-9, abs=1e-12)
    # and fitting from near either lands on equally good minima
    res = fit_arm(obj, torch.stack([q, _half_turn(q)]), torch.stack([beta, -beta]) + 0.05)
    assert abs(float(res.best_cost[0] - res.best_cost[1])) < 1e-3 * float(res.best_cost[0])
    assert float(res.elbow_rad[1]) < 0 < float(res.elbow_rad[0])


def test_lean_shoulder_prior_is_model_penalty(model) -> None:  # type: ignore[no-untyped-def]
    """The fit's prior (the library's unchecked fast path) answers like the checked penalty."""
    from armtrack.limits.rotations import random_quaternion

    q = random_quaternion(500, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    lean = ShoulderPrior(model)
    ref = model.penalty(q)
    for sign in (1.0, -1.0):  # the double cover
        got = lean(sign * q)
        worst = int(torch.argmax((got - ref).abs()))
        assert torch.allclose(got, ref, atol=1e-10), (
            f"worst at {worst}: {got[worst]} vs {ref[worst]}"
        )


def test_shoulder_prior_signed_residual_is_the_residual_before_relu(model) -> None:  # type: ignore[no-untyped-def]
    from armtrack.limits.rotations import random_quaternion

    q = random_quaternion(300, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    prior = ShoulderPrior(model)
    u = prior.signed_residual(q)
    assert bool((u < 0).any()) and bool((u > 0).any()), "probes on both sides of the boundary"
    assert torch.equal(torch.relu(u), prior.residual(q))
    assert torch.allclose(u, -model.level(q) / model.boundary_scale, rtol=1e-12, atol=1e-12)


def test_linearise_splits_off_the_shoulder_prior(model, body: ArmBody) -> None:  # type: ignore[no-untyped-def]
    """``grad = grad_rest + 2·relu(u)·J`` outside, the prior's Jacobian is ``∂u/∂θ``."""
    q_true = _pose_q(75, 45, 30).to(torch.float64)
    T = torch.tensor(T_SCENE)
    pts = torch.as_tensor(
        synthetic_arm_cloud(q_true.numpy(), 70.0, body, T_SCENE, viewpoints_mm=VIEWPOINTS, seed=3)
    )
    obj = ArmObjective(pts, body, T, load_config(FitConfig, {"prior": "both"}), model)
    q = torch.stack([q_true, _half_turn(q_true)])  # inside and far outside
    b = torch.tensor([math.radians(70.0), math.radians(70.0)], dtype=torch.float64)
    lin = obj.linearise(q, b)
    u0, J = lin.prior_signed, lin.prior_jacobian
    assert float(u0[0]) < 0 < float(u0[1])
    expect = lin.grad_rest + 2.0 * torch.relu(u0)[:, None] * J
    assert torch.allclose(lin.grad, expect, rtol=1e-6, atol=1e-9)
    h = 1e-5
    prior = ShoulderPrior(model)
    w = math.sqrt(obj.cfg.shoulder_weight)
    for j in range(3):
        d = torch.zeros(2, 3, dtype=torch.float64)
        d[:, j] = h
        cd = (prior.signed_residual(retract(q, d)) - prior.signed_residual(retract(q, -d))) * (
            w / (2 * h)
        )
        assert torch.allclose(J[:, j], cd, rtol=1e-3, atol=1e-5), (j, J[:, j], cd)
    assert torch.allclose(J[:, 3], torch.zeros(2, dtype=torch.float64))  # no elbow dependence
    g, H, _ = obj.normal_equations(q, b)
    assert torch.equal(g, lin.grad) and torch.equal(H, lin.hessian)


def testpiecewise_step_minimises_the_piecewise_model() -> None:
    """``piecewise_step`` is the stationary point of ½ΔᵀAΔ + gᵀΔ + relu(u0 + J·Δ)², on both
    branches (the prior inactive at the step, and active)."""
    gen = torch.Generator().manual_seed(0)
    B = 64
    M = torch.randn(B, 4, 4, generator=gen, dtype=torch.float64)
    A = M @ M.transpose(-1, -2) + 0.1 * torch.eye(4, dtype=torch.float64)
    g = torch.randn(B, 4, generator=gen, dtype=torch.float64)
    J = torch.randn(B, 4, generator=gen, dtype=torch.float64)
    u0 = torch.randn(B, generator=gen, dtype=torch.float64)
    step = piecewise_step(A, g, J, u0)
    y = u0 + (J * step).sum(-1)
    stationarity = (A @ step[..., None])[..., 0] + g + 2.0 * torch.relu(y)[:, None] * J
    assert float(stationarity.abs().max()) < 1e-9, float(stationarity.abs().max())
    active = y > 0
    assert 4 < int(active.sum()) < B - 4, "both branches should be exercised"
    # where the prior is active at the step, the plain step would have crossed the boundary
    free = -torch.linalg.solve(A, g[..., None])[..., 0]
    assert bool((u0 + (J * free).sum(-1))[active].gt(0).all())
    assert torch.allclose(step[~active], free[~active], rtol=1e-12, atol=1e-12)


def testsecant_update_makes_the_prior_model_exact_along_a_rejected_step() -> None:
    """After a trial that left the valid set farther than ``u0 + J·Δ`` promised, the updated
    Jacobian reproduces the trial's residual along that step; other rows are left alone."""
    gen = torch.Generator().manual_seed(3)
    B = 64
    J = torch.randn(B, 4, generator=gen, dtype=torch.float64)
    J[:, 3] = 0.0  # the prior does not depend on the elbow
    u0 = -torch.rand(B, generator=gen, dtype=torch.float64)
    step = torch.randn(B, 4, generator=gen, dtype=torch.float64)
    pred = u0 + (J * step).sum(-1)
    u_try = torch.where(
        torch.arange(B) % 4 == 0,
        torch.zeros(B, dtype=torch.float64),  # landed inside: u_try unknown (relu)
        pred.clamp_min(0.0) + torch.rand(B, generator=gen, dtype=torch.float64),
    )
    u_try[1::8] = (0.5 * pred[1::8]).clamp_min(1e-3)  # some no farther out than predicted...
    rows = torch.arange(B) % 3 != 0  # ...and some not rejected
    J2 = secant_update(J, u0, step, u_try**2, rows)
    upd = rows & (u_try > 0) & (u_try > pred)
    assert 10 < int(upd.sum()) < B - 10
    assert torch.allclose((u0 + (J2 * step).sum(-1))[upd], u_try[upd], rtol=0, atol=1e-12)
    assert torch.equal(J2[~upd], J[~upd])
    assert bool((J2[:, 3] == 0).all())
    # rank one along the step's rotation: J's part across it is kept
    d = step[:, :3]
    across = (J2 - J)[:, :3] - ((J2 - J)[:, :3] * d).sum(-1, keepdim=True) * d / (d * d).sum(
        -1, keepdim=True
    )
    assert float(across.abs().max()) < 1e-12


def test_penalty_gradient_moves_half_turned_shoulder_back(model) -> None:  # type: ignore[no-untyped-def]
    q_true = _pose_q(75, 45, 30).to(torch.float64)
    assert bool(model.contains(q_true))
    q = _half_turn(q_true).clone()
    assert not bool(model.contains(q)), "the half-turned shoulder should be outside the range"
    p0 = float(model.penalty(q))
    for _ in range(200):
        x = q.clone().requires_grad_(True)
        model.penalty(x / x.norm()).backward()
        if float(model.penalty(q)) == 0.0:
            break
        q = q - 0.05 * x.grad
        q = q / q.norm()
    assert float(model.penalty(q)) < 1e-3 * p0, f"penalty {p0:.3g} -> {float(model.penalty(q)):.3g}"
    assert float(model.distance_deg(q)) > -2.0


def test_project_keeps_valid_pose_and_fixes_invalid(model) -> None:  # type: ignore[no-untyped-def]
    q = _pose_q(75, 45, 30).to(torch.float64)
    assert torch.equal(model.project(q), q)
    fixed = model.project(_half_turn(q))
    assert bool(model.contains(fixed))


@pytest.mark.parametrize(("prior", "m2d"), [("none", 0.0), ("both", 0.0), ("both", 0.5)])
def test_fit_recovers_pose_from_perturbed_start(
    body: ArmBody, model, prior: str, m2d: float
) -> None:  # type: ignore[no-untyped-def]
    q = _pose_q(70, 45, -20)
    T = torch.tensor(T_SCENE)
    pts_np = synthetic_arm_cloud(q.numpy(), 60.0, body, T_SCENE, viewpoints_mm=VIEWPOINTS, seed=1)
    cfg = load_config(FitConfig, {"prior": prior, "model_to_data_weight": m2d})
    pts = select_arm_points(pts_np, body, T, cfg, seed=0)
    obj = ArmObjective(pts, body, T, cfg, model, VIEWPOINTS)
    q0 = quaternion_multiply(q, axis_angle_to_quaternion(torch.tensor([0.25, 0.1, -0.1]).double()))
    res = fit_arm(obj, q0[None], torch.tensor([math.radians(45.0)]))
    assert res.status[0] == "converged"
    pose = res.terms.pose[0]
    true = forward_kinematics(q, torch.tensor(math.radians(60.0)).double(), body, T)
    err = float(torch.linalg.vector_norm(pose.wrist_mm - true.wrist_mm))
    assert err < 10.0, f"wrist error {err:.1f} mm"
    tw = abs(float(twist_deg(res.shoulder_q[0]) - twist_deg(q)))
    assert tw < 5.0
    assert res.history.shape[1] == 1 and float(res.history[-1, 0]) <= float(res.history[0, 0])


def test_search_with_limits_picks_the_valid_branch(body: ArmBody, model) -> None:  # type: ignore[no-untyped-def]
    q = _pose_q(75, 45, 30)
    T = torch.tensor(T_SCENE)
    pts_np = synthetic_arm_cloud(q.numpy(), 80.0, body, T_SCENE, viewpoints_mm=VIEWPOINTS, seed=2)
    cfg = load_config(FitConfig, {"prior": "both"})
    obj = ArmObjective(select_arm_points(pts_np, body, T, cfg), body, T, cfg, model, VIEWPOINTS)
    res = search_initial_pose(obj)
    assert float(res.elbow_rad[0]) > 0
    d = float(twist_deg(res.shoulder_q[0]) - twist_deg(q))
    assert abs((d + 180) % 360 - 180) < 10.0
    assert torch.all(res.best_cost[:-1] <= res.best_cost[1:])  # sorted, winner first


def test_statuses_max_iter_and_diverged(body: ArmBody) -> None:
    q = _pose_q(70, 45, -20)
    T = torch.tensor(T_SCENE)
    pts = torch.as_tensor(synthetic_arm_cloud(q.numpy(), 60.0, body, T_SCENE, seed=4))
    one = load_config(FitConfig, {"prior": "none", "max_iter": 1})
    far = _pose_q(150, -90, 0)  # arm raised the other way: no point near it
    res = fit_arm(ArmObjective(pts, body, T, one), torch.stack([q, far]), torch.tensor([0.3, 0.3]))
    assert res.status[0] == "max_iter"
    assert res.status[1] == "diverged"
    assert res.iterations.tolist() == [1, 1]


def test_prior_without_model_is_an_error(body: ArmBody) -> None:
    with pytest.raises(ValueError, match="joint-limit model"):
        ArmObjective(torch.zeros(10, 3), body, torch.eye(4), FitConfig(prior="both"))


def test_config_unknown_key_and_shipped_configs() -> None:
    with pytest.raises(ConfigError, match="unknown key"):
        load_config(FitConfig, {"prior": "both", "wieght": 1})
    from armtrack.tracker.fitting.sequence import TrackConfig
    from armtrack.tracker.stages.upper_track import UpperRunConfig

    for path in sorted((REPO / "configs" / "track").glob("*.yaml")):
        if path.name.endswith("_scene.yaml"):
            continue
        # the upper body's run config is its own type; the rest are single-arm TrackConfigs
        load_config(UpperRunConfig if path.name == "upper.yaml" else TrackConfig, path)


@pytest.mark.parametrize(
    ("spelling", "shoulder", "elbow"),
    [
        ("both", True, True),
        ("shoulder", True, False),
        ("elbow", False, True),
        ("none", False, False),
    ],
)
def test_prior_switch_is_typed_and_keeps_its_spelling(
    spelling: str, shoulder: bool, elbow: bool
) -> None:
    """``fit.prior`` loads from its YAML spelling into a :class:`Prior` with typed switches, and
    saves (and prints) as the same word, so saved configs and experiment grids stay as they are."""
    from armtrack.config import config_to_dict
    from armtrack.tracker.fitting.fit_config import PRIOR_MODES, Prior

    cfg = load_config(FitConfig, {}, [f"prior={spelling}"])
    assert cfg.prior is Prior(spelling) and cfg.prior == spelling
    assert (cfg.prior.uses_shoulder, cfg.prior.uses_elbow) == (shoulder, elbow)
    saved = config_to_dict(cfg)["prior"]
    assert saved == spelling and type(saved) is str and f"{cfg.prior}" == spelling
    assert load_config(FitConfig, config_to_dict(cfg)) == cfg
    assert spelling in PRIOR_MODES
    with pytest.raises(ConfigError, match="prior: Input should be 'none', 'elbow'"):
        load_config(FitConfig, {"prior": "shoulders"})


def test_fitting_modules_import_no_cycle() -> None:
    """The modules of ``tracker/fitting`` import each other in one direction only (imports under
    ``TYPE_CHECKING`` and inside functions count too)."""
    import ast

    folder = REPO / "tracker" / "fitting"
    prefix = "armtrack.tracker.fitting."
    graph: dict[str, set[str]] = {}
    for path in folder.glob("*.py"):
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith(prefix):
                deps.add(node.module.removeprefix(prefix))  # type: ignore[union-attr]
            elif isinstance(node, ast.Import):
                deps |= {
                    a.name.removeprefix(prefix) for a in node.names if a.name.startswith(prefix)
                }
        graph[path.stem] = deps

    def reaches(start: str, goal: str, seen: set[str]) -> bool:
        for nxt in graph.get(start, ()):
            if nxt == goal or (nxt not in seen and reaches(nxt, goal, seen | {nxt})):
                return True
        return False

    cycles = sorted(m for m in graph if reaches(m, m, {m}))
    assert not cycles, f"import cycles through {cycles}"


def test_view3d_gives_each_trajectory_its_own_colour() -> None:
    """``view3d.png``: fitted and true elbow and wrist each have a colour and a legend entry."""
    from types import SimpleNamespace

    from matplotlib.colors import to_hex

    from armtrack.plotting import pyplot
    from armtrack.tracker.fitting.figures import VIEW3D_COLOURS, view3d_figure

    t = np.linspace(0.0, 1.0, 5)[:, None]
    elbow, wrist = t * [100.0, 0.0, 0.0], t * [0.0, 200.0, 0.0] + [0.0, 0.0, -300.0]
    poses = [
        SimpleNamespace(shoulder_mm=np.zeros(3), elbow_mm=e, wrist_mm=w)
        for e, w in zip(elbow, wrist, strict=True)
    ]
    fig = view3d_figure(poses, SimpleNamespace(elbow_mm=elbow, wrist_mm=wrist), "both")
    try:
        ax = fig.axes[0]
        by_label = {ln.get_label(): to_hex(ln.get_color()) for ln in ax.get_lines()}
        labels = ("fit elbow", "fit wrist", "true elbow", "true wrist")
        colours = [by_label[k] for k in labels]
        assert len(set(colours)) == 4, dict(zip(labels, colours, strict=True))
        assert colours == [to_hex(VIEW3D_COLOURS[k]) for k in labels]
        legend = ax.get_legend()
        assert legend is not None
        assert sorted(x.get_text() for x in legend.get_texts()) == sorted(labels)
    finally:
        pyplot().close(fig)


def test_certified_skips_leave_the_fit_unchanged(
    body: ArmBody, model, monkeypatch: pytest.MonkeyPatch
) -> None:  # type: ignore[no-untyped-def]
    """Skipping the prior inside its certified radius changes nothing but the work done."""
    q = _pose_q(70, 45, -20)
    assert float(model.inside_radius_rad(q)) > 0.05, "the test pose should lie well inside"
    T = torch.tensor(T_SCENE)
    pts_np = synthetic_arm_cloud(q.numpy(), 60.0, body, T_SCENE, viewpoints_mm=VIEWPOINTS, seed=1)
    cfg = load_config(FitConfig, {"prior": "both"})
    obj = ArmObjective(select_arm_points(pts_np, body, T, cfg, seed=0), body, T, cfg, model)
    # a start a few degrees off and one far outside (the batch with it cannot skip)
    near = quaternion_multiply(
        q, axis_angle_to_quaternion(torch.tensor([0.05, 0.03, -0.02]).double())
    )
    b0 = torch.tensor([math.radians(55.0)], dtype=torch.float64)
    fast = fit_arm(obj, near[None], b0)
    assert fast.prior_skips > 0 and fast.prior_evaluations == 0, "deep inside: all skipped"
    both = fit_arm(obj, torch.stack([near, _half_turn(near)]), b0.expand(2))
    assert both.prior_evaluations > 0
    # the same fits with the certificate switched off (radius 0: the prior always evaluated)
    real = ShoulderPrior.signed_residual_and_radius

    def no_radius(self, q):  # type: ignore[no-untyped-def]
        u, rad = real(self, q)
        return u, torch.zeros_like(rad)

    monkeypatch.setattr(ShoulderPrior, "signed_residual_and_radius", no_radius)
    slow = fit_arm(obj, near[None], b0)
    assert slow.prior_skips == 0 and slow.prior_evaluations > 0
    assert int(slow.iterations[0]) == int(fast.iterations[0])
    assert torch.allclose(fast.shoulder_q, slow.shoulder_q, atol=1e-9)
    assert torch.allclose(fast.elbow_rad, slow.elbow_rad, atol=1e-9)
    assert torch.allclose(fast.best_cost, slow.best_cost, rtol=1e-9)
    assert float(fast.terms.shoulder_prior[0]) == 0.0
