"""The articulated arm body: segment and torso sizes (mm) and the part ids of the label images.

Coordinate conventions (the ones of :mod:`armtrack.limits.frames`, written down there once):

* **Thorax frame** — the ISB thorax frame: origin at IJ (the incisura jugularis, top of the
  sternum), **X forward**, **Y up**, **Z right**. Every offset below is in this frame, in mm.
  ``T_world_thorax`` (4×4, mm) places it in the world; it comes from the scene.
* **Upper-arm frame** — columns ``a1`` (shoulder → elbow), ``a2`` (the elbow's hinge axis),
  ``a3 = a1 × a2``; its rotation relative to the thorax is the shoulder rotation
  (:func:`armtrack.limits.frames_from_markers`). The upper-arm capsule runs along its local ``+x``.
* **Forearm frame** — the upper-arm frame turned by the elbow flexion ``β`` about ``+y``; the
  forearm capsule and the hand run along its local ``+x``, which is
  ``R_upper · (cos β, 0, −sin β)``. The hand's thickness is along the hinge axis ``+y`` (palm
  facing the body with the forearm pointing forward from a hanging arm).

Only a right arm is modelled (left arms are mirrored into the right-arm convention in
:mod:`armtrack.limits`). Part ids, shared with the renderer's label images: 0 background, 1 torso
(with neck and head), 2 upper arm, 3 forearm, 4 hand.

Example:
    >>> body = ArmBody()
    >>> body.upper_arm.length_mm, body.forearm.radius_mm
    (300.0, 35.0)
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import Field
from pydantic.dataclasses import dataclass

from armtrack.config import STRICT, load_config

__all__ = [
    "PART_BACKGROUND",
    "PART_FOREARM",
    "PART_HAND",
    "PART_IDS",
    "PART_TORSO",
    "PART_UPPER_ARM",
    "ArmBody",
    "ForearmShape",
    "HandShape",
    "HeadShape",
    "TorsoShape",
    "UpperArmShape",
    "load_body",
]

PART_BACKGROUND = 0
PART_TORSO = 1
PART_UPPER_ARM = 2
PART_FOREARM = 3
PART_HAND = 4
#: Part name → id in the label images.
PART_IDS = {"background": 0, "torso": 1, "upper_arm": 2, "forearm": 3, "hand": 4}

Mm = Annotated[float, Field(gt=0.0)]
"""A strictly positive length in millimetres."""
Vec3 = tuple[float, float, float]
Size3 = tuple[Mm, Mm, Mm]


@dataclass(config=STRICT)
class UpperArmShape:
    """The upper arm: a capsule from the shoulder along the upper-arm frame's ``+x``."""

    length_mm: Mm = 300.0
    """Shoulder (glenohumeral centre) → elbow length, mm."""
    radius_mm: Mm = 45.0
    """Capsule radius, mm (the hemispherical caps reach this far beyond each joint)."""


@dataclass(config=STRICT)
class ForearmShape:
    """The forearm: a capsule from the elbow along the forearm frame's ``+x``."""

    length_mm: Mm = 260.0
    """Elbow → wrist length, mm."""
    radius_mm: Mm = 35.0
    """Capsule radius, mm."""


@dataclass(config=STRICT)
class TorsoShape:
    """The trunk: an ellipsoid axis-aligned with the thorax frame, and a shoulder-girdle capsule."""

    centre_mm: Vec3 = (-50.0, -230.0, 0.0)
    """Ellipsoid centre in the thorax frame (X forward, Y up, Z right), mm from IJ."""
    semi_axes_mm: Size3 = (105.0, 270.0, 150.0)
    """Semi-axes along thorax X (depth), Y (height) and Z (half width), mm."""
    girdle_centre_mm: Vec3 = (-40.0, -45.0, 0.0)
    """Centre of the shoulder-girdle capsule (the line between the shoulders), thorax frame, mm."""
    girdle_half_length_mm: Mm = 150.0
    """Half length of the girdle capsule's axis, which runs along thorax Z (side to side), mm."""
    girdle_radius_mm: Mm = 55.0
    """Radius of the girdle capsule, mm (its end caps round off the shoulders)."""


@dataclass(config=STRICT)
class HeadShape:
    """Neck (a capsule going up from near IJ) and head (a sphere); both drawn as torso."""

    neck_base_mm: Vec3 = (-35.0, -10.0, 0.0)
    """Bottom of the neck capsule's axis in the thorax frame, mm; the capsule runs along +Y."""
    neck_length_mm: Mm = 130.0
    """Length of the neck capsule's axis, mm."""
    neck_radius_mm: Mm = 55.0
    """Neck radius, mm."""
    head_centre_mm: Vec3 = (-10.0, 230.0, 0.0)
    """Head centre in the thorax frame, mm."""
    head_radius_mm: Mm = 100.0
    """Head radius, mm."""


@dataclass(config=STRICT)
class HandShape:
    """The hand as an ellipsoid carried by the forearm frame (no wrist joint)."""

    offset_mm: Mm = 80.0
    """Distance from the wrist to the hand's centre along the forearm's +x, mm."""
    semi_axes_mm: Size3 = (85.0, 22.0, 45.0)
    """Semi-axes along the forearm frame's x (length), y (thickness, the hinge axis) and z (width), mm."""


@dataclass(config=STRICT)
class ArmBody:
    """Sizes of the articulated right arm and the trunk it hangs from (all lengths in mm)."""

    shoulder_offset_mm: Vec3 = (-40.0, -50.0, 180.0)
    """Glenohumeral centre in the thorax frame (X forward, Y up, Z right), mm from IJ."""
    upper_arm: UpperArmShape = Field(default_factory=UpperArmShape)
    """Upper arm: shoulder → elbow capsule."""
    forearm: ForearmShape = Field(default_factory=ForearmShape)
    """Forearm: elbow → wrist capsule."""
    hand: HandShape = Field(default_factory=HandShape)
    """Hand ellipsoid beyond the wrist."""
    torso: TorsoShape = Field(default_factory=TorsoShape)
    """Trunk ellipsoid."""
    head: HeadShape | None = Field(default_factory=HeadShape)
    """Neck and head (``null`` in YAML to leave them out)."""
    texture_seed: int = 0
    """Base seed of the primitives' surface textures (each primitive adds its part id)."""


def load_body(source: str | Path | dict | None = None, overrides: tuple[str, ...] = ()) -> ArmBody:
    """Load an :class:`ArmBody` from a YAML file or mapping (``None``: the defaults).

    Raises:
        armtrack.config.ConfigError: unreadable YAML, unknown keys, non-positive sizes; the
            message names the file and the field.
    """
    return load_config(ArmBody, source, overrides)
