"""Fixtures for the tracker tests: the repository, the default body, random thorax poses."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from armtrack.tracker.fitting.body import ArmBody

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def repo() -> Path:
    return REPO


@pytest.fixture
def body() -> ArmBody:
    return ArmBody()


def random_rotation(
    *shape: int, generator: torch.Generator, dtype: torch.dtype = torch.float64
) -> torch.Tensor:
    """Uniform random rotation matrices ``(*shape, 3, 3)``."""
    from armtrack.limits.rotations import quaternion_to_matrix, random_quaternion

    return quaternion_to_matrix(random_quaternion(*shape, generator=generator, dtype=dtype))


def random_rigid(
    *shape: int, generator: torch.Generator, dtype: torch.dtype = torch.float64
) -> torch.Tensor:
    """Random rigid transforms ``(*shape, 4, 4)`` with translations up to ±2000 mm."""
    T = torch.zeros(*shape, 4, 4, dtype=dtype)
    T[..., :3, :3] = random_rotation(*shape, generator=generator, dtype=dtype)
    T[..., :3, 3] = (torch.rand(*shape, 3, generator=generator, dtype=dtype) - 0.5) * 4000.0
    T[..., 3, 3] = 1.0
    return T
