"""The ``generate.suite`` block of an experiment file: scene families of controlled difficulty.

Each entry names a family of :mod:`armtrack.tracker.synthetic.prior_suite`, its seeds and a grid
of its parameters; :func:`suite_entries` expands the entries into upper-body scene mappings, which
the planner (:func:`armtrack.tracker.experiments.experiment.plan_experiment`) renders like scene
files: the render task holds the resolved scene, so nothing is written before the batch runs and
the same entries give the same task ids. Each scene's tags (``family``, ``straight_twist_deg``,
``cameras``, …: :data:`armtrack.tracker.synthetic.prior_suite.TAG_KEYS`) go into its runs'
labels as ``suite.<tag>``, summary columns between ``setting`` and ``status``.

Example (``configs/experiments/prior_study.yaml`` is the full one)::

    body: upper
    generate:
      suite:
        - {family: trap, seeds: [0, 1], params: {straight_twist_deg: [60, 120], elevation_deg: 60}}
        - {family: ordinary, seeds: [0, 1]}
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Annotated, Any

from pydantic import Field
from pydantic.dataclasses import dataclass as pydantic_dataclass

from armtrack.config import STRICT, ConfigError

__all__ = ["TAG_PREFIX", "SuiteFamily", "suite_entries"]

#: Prefix of the tag columns in the labels and ``summary.csv`` (``suite.family``, …).
TAG_PREFIX = "suite."


@pydantic_dataclass(config=STRICT)
class SuiteFamily:
    """One entry of ``generate.suite``: a family, its seeds and a grid of its parameters."""

    family: str
    """A family of :data:`armtrack.tracker.synthetic.prior_suite.FAMILIES` (``trap``, ``edge``,
    ``ordinary``, ``occluded``, ``fast``, ``two_cameras``, ``noisy``, ``lost``)."""
    seeds: list[int] = dataclasses.field(default_factory=lambda: [0])
    """Seeds of the motion (and of the sensor noise and the light); one scene per seed."""
    params: dict[str, Any] = dataclasses.field(default_factory=dict)
    """The family's parameters, each a list of values (a grid) or one value; unlisted ones keep
    the family's defaults."""
    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.=+-]*$")] | None = None
    """Prefix of the scene names (default: the family's name)."""


def suite_entries(
    families: Sequence[SuiteFamily], where: str = "generate.suite"
) -> list[tuple[str, dict[str, Any], dict[str, Any]]]:
    """``(name, scene mapping, tags)`` of every scene of ``families``, in order
    (:func:`armtrack.tracker.synthetic.prior_suite.suite_scenes`).

    Raises:
        ConfigError: an unknown family or parameter, or a motion its family refuses, naming
            the entry (``generate.suite[2] (trap_tw170_s0): …``).
    """
    from armtrack.tracker.synthetic.prior_suite import suite_scenes

    spec = [
        {"family": f.family, "seeds": list(f.seeds), "params": dict(f.params)}
        | ({"name": f.name} if f.name else {})
        for f in families
    ]
    try:
        return suite_scenes(spec)
    except ValueError as err:
        raise ConfigError(f"{where}{str(err).removeprefix('suite')}") from None
