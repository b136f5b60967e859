"""Baseline limit models: fitting, shapes, double cover, and clamps that land inside."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from armtrack.limits.baselines import (
    EulerBox,
    NearestNeighbourField,
    SwingTwistCone,
    _circular_interval,
)
from armtrack.limits.frames import frames_from_markers
from armtrack.limits.rotations import geodesic_angle, random_quaternion
from armtrack.limits.synth import SyntheticSubject, generate_trials

MODELS = [EulerBox, SwingTwistCone, NearestNeighbourField]


@pytest.fixture(scope="module")
def trial_quaternions() -> torch.Tensor:
    trials = generate_trials(SyntheticSubject(), n_frames=3000, noise_mm=1.5, seed=0)
    return frames_from_markers(trials.markers).quaternions


@pytest.fixture(scope="module", params=MODELS, ids=lambda c: c.__name__)
def model(request, trial_quaternions):
    return request.param.fit(trial_quaternions)


@pytest.mark.parametrize("shape", [(), (7,), (3, 4, 5)])
def test_shapes_and_double_cover(model, shape: tuple[int, ...]) -> None:
    q = random_quaternion(*shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    c = model.contains(q)
    assert c.shape == shape and c.dtype == torch.bool
    assert torch.equal(c, model.contains(-q))
    p = model.project(q)
    assert p.shape == (*shape, 4) and p.dtype == torch.float64
    assert torch.allclose(p.norm(dim=-1), torch.ones(shape, dtype=torch.float64))


def test_fits_its_own_data(model, trial_quaternions) -> None:
    assert isinstance(model.name, str) and model.name
    assert float(model.contains(trial_quaternions).double().mean()) > 0.95


def test_project_lands_inside_and_leaves_inside_alone(model) -> None:
    q = random_quaternion(3000, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    p = model.project(q)
    assert bool(model.contains(p).all()), f"{model.name}: the clamp must land inside its own model"
    inside = model.contains(q)
    assert torch.allclose(p[inside], q[inside], atol=1e-12, rtol=0)
    # idempotent
    assert float(geodesic_angle(model.project(p), p).max()) < 1e-6
    # the projection of -q is the same rotation
    assert float(geodesic_angle(model.project(-q), p).max()) < 1e-6


def test_euler_angles_round_trip() -> None:
    q = SyntheticSubject().sample_valid(1000, torch.Generator().manual_seed(3))
    back = EulerBox.from_angles_deg(EulerBox.angles_deg(q))
    assert float(geodesic_angle(back, q).max()) < 1e-9


def test_convention_euler_box_angles() -> None:
    """Z-X-Y: arm hanging = (0, 0, 0); flexion > 0 moves the arm forward."""
    from armtrack.limits.synth import compose_swing_twist

    rest = compose_swing_twist(torch.tensor(0.0), torch.tensor(0.0), torch.tensor(0.0))
    assert torch.allclose(EulerBox.angles_deg(rest), torch.zeros(3, dtype=torch.float64), atol=1e-9)
    flexed = compose_swing_twist(torch.tensor(40.0), torch.tensor(90.0), torch.tensor(0.0))
    assert torch.allclose(
        EulerBox.angles_deg(flexed), torch.tensor([40.0, 0.0, 0.0], dtype=torch.float64), atol=1e-9
    )


def test_circular_interval_handles_the_wrap() -> None:
    a = np.concatenate([np.linspace(150.0, 180.0, 50), np.linspace(-180.0, -150.0, 50)])
    lo, hi = _circular_interval(a, 0.0, 100.0)
    assert lo == pytest.approx(150.0) and hi == pytest.approx(210.0)
    lo, hi = _circular_interval(np.linspace(-20.0, 30.0, 101), 0.0, 100.0)
    assert (lo, hi) == (pytest.approx(-20.0), pytest.approx(30.0))


def test_nearest_neighbour_radius_rule(trial_quaternions) -> None:
    field = NearestNeighbourField.fit(trial_quaternions)
    assert 0.5 < field.radius_deg < 45.0
    assert NearestNeighbourField.fit(trial_quaternions, radius_deg=5.0).radius_deg == 5.0
    q = random_quaternion(500, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    p = field.project(q)
    outside = ~field.contains(q)
    moved = torch.rad2deg(geodesic_angle(q[outside], p[outside]))
    assert bool((moved > 0).all())


@pytest.mark.parametrize("cls", MODELS, ids=lambda c: c.__name__)
def test_fit_rejects_bad_input(cls) -> None:
    with pytest.raises(ValueError, match="quaternions"):
        cls.fit(torch.zeros(1, 4, dtype=torch.float64) + 0.5)
    with pytest.raises(ValueError, match="quaternions"):
        cls.fit(torch.full((5, 4), float("nan"), dtype=torch.float64))
    with pytest.raises(ValueError):
        cls.fit(torch.zeros(5, 3, dtype=torch.float64))
