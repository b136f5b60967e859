"""Fixtures shared by the limits tests: one short fit of the default synthetic subject."""

from __future__ import annotations

import pytest
import torch

from armtrack.limits import JointLimitModel
from armtrack.limits.synth import SyntheticSubject

#: A short guided fit (no refinement): seconds instead of the default's ~20 s, same code paths.
FAST = {"guided": {"steps": 60, "refine_rounds": 0}}


@pytest.fixture(scope="session")
def fast_model() -> JointLimitModel:
    """A model fitted on 3,000 valid orientations of the default subject (seeded), shared by
    the test modules that only query it (nothing may modify it)."""
    q = SyntheticSubject().sample_valid(3000, torch.Generator().manual_seed(0))
    return JointLimitModel.fit(q, FAST)
