"""The lookup grid behind large ``contains`` calls: the same answer as ``level(x) >= 0``.

Its labels come from interval bounds on the level over each cell, and its query clamps padded
cell coordinates; so the checks are exact equality with the field on points that stress both:
random points in the grid's box and across the whole chart, points far outside the box on every
side, points exactly on cell faces and corners, both dtypes, and the model's own ``contains``
once the grid is built.
"""

from __future__ import annotations

import math

import pytest
import torch

from armtrack.limits import JointLimitModel, random_quaternion
from armtrack.limits.lookup import INSIDE, OUTSIDE, UNCERTAIN, LookupGrid
from armtrack.limits.model import _LOOKUP_MIN_BATCH


@pytest.fixture(scope="module")
def model(fast_model: JointLimitModel) -> JointLimitModel:
    return fast_model


@pytest.fixture(scope="module")
def grid(model: JointLimitModel) -> LookupGrid:
    return LookupGrid.build(model.blobs, model.chart.radius)


def _exact(model: JointLimitModel, x: torch.Tensor) -> torch.Tensor:
    return model.blobs.to(x.dtype).level(x) >= 0


def _box(grid: LookupGrid) -> tuple[torch.Tensor, torch.Tensor]:
    dims = torch.tensor(grid.labels.shape, dtype=torch.float64)
    return grid.lo, grid.lo + dims * grid.h


def test_labels_are_mixed_and_the_shell_is_thin(grid: LookupGrid) -> None:
    counts = {lab: int((grid.labels == lab).sum()) for lab in (INSIDE, OUTSIDE, UNCERTAIN)}
    assert all(c > 0 for c in counts.values()), counts
    assert 0.0 < grid.uncertain_fraction < 0.1, grid.uncertain_fraction


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_random_points_in_the_box_and_beyond(
    model: JointLimitModel, grid: LookupGrid, dtype: torch.dtype
) -> None:
    gen = torch.Generator().manual_seed(0)
    lo, hi = _box(grid)
    span = hi - lo
    # 30% margin on every side: points below lo and above hi on each axis, and inside
    u = torch.rand(200_000, 3, generator=gen, dtype=torch.float64) * 1.6 - 0.3
    x = (lo + u * span).to(dtype)
    g = (
        grid
        if dtype == torch.float64
        else LookupGrid.build(model.blobs.to(dtype), model.chart.radius)
    )
    got = g.contains(x)
    assert got.dtype == torch.bool and got.shape == (200_000,)
    assert torch.equal(got, _exact(model, x))
    assert 0.02 < float(got.double().mean()) < 0.9


def test_far_points_and_every_face(model: JointLimitModel, grid: LookupGrid) -> None:
    lo, hi = _box(grid)
    mid = 0.5 * (lo + hi)
    pts = []
    for axis in range(3):
        for value in (lo[axis] - 100.0, lo[axis] - 1e-9, hi[axis], hi[axis] + 1e-9, 1e6):
            p = mid.clone()
            p[axis] = value
            pts.append(p)
    x = torch.stack([*pts, torch.full((3,), -1e6, dtype=torch.float64)])
    assert not bool(grid.contains(x).any())
    assert torch.equal(grid.contains(x), _exact(model, x))


def test_points_on_cell_faces_and_corners(model: JointLimitModel, grid: LookupGrid) -> None:
    """Lattice points ``lo + k h`` (and just below them) sit where truncation picks the cell."""
    gen = torch.Generator().manual_seed(1)
    dims = torch.tensor(grid.labels.shape)
    k = torch.stack([torch.randint(0, int(d) + 1, (20_000,), generator=gen) for d in dims], -1)
    x = grid.lo + k.to(torch.float64) * grid.h
    below = x - 1e-12
    for pts in (x, below):
        assert torch.equal(grid.contains(pts), _exact(model, pts))


def test_model_contains_uses_the_grid_and_agrees(model: JointLimitModel) -> None:
    fresh = JointLimitModel.from_dict(model.to_dict())
    q = random_quaternion(
        _LOOKUP_MIN_BATCH + 1000, generator=torch.Generator().manual_seed(2), dtype=torch.float64
    )
    got = fresh.contains(q)
    assert fresh._on(q).lookup is not None, "a batch this large builds the lookup grid"
    assert torch.equal(got, fresh.level(q) >= 0)
    # and small batches afterwards go through the same grid
    assert torch.equal(fresh.contains(q[:10]), fresh.level(q[:10]) >= 0)
    assert math.isfinite(float(fresh.level(q[:1])))
