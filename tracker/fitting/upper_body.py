"""Sizes of the tracker's upper body (torso, neck and head, both arms, flat hands) and their priors.

Coordinate conventions (those of :mod:`armtrack.limits.frames`, written down there once): every
position below is in the ISB **thorax frame** — origin IJ (top of the sternum), **X forward**,
**Y up**, **Z right** — in millimetres. The torso, neck and head are symmetric about the sagittal
plane (``Z = 0``), so their centres carry ``(X, Y)`` only; each shoulder has its own offset (the
left one with ``Z < 0``). Both arms share segment lengths and radii.

The model's shapes (:mod:`armtrack.tracker.fitting.upper_surface` draws them):

* torso: an ellipsoid axis-aligned with the thorax frame, plus a shoulder-girdle capsule along Z;
* neck: a capsule going up (+Y) from its base; head: a sphere (rigid on the thorax);
* upper arm, forearm: capsules shoulder → elbow → wrist;
* hand: a flat slab from the wrist along the hand frame's ``+x``, ``length × width × thickness``
  with rounded edges (a rectangle swept by a sphere of diameter ``thickness``); thickness along the
  hand frame's ``y``, width along its ``z``, so pronation (a turn about ``x``) changes its outline.

For an optimiser, :func:`sizes_to_tensor` / :func:`sizes_from_tensor` map the sizes to a vector
``(S,)`` in the order of :data:`SIZE_NAMES` (``S =`` :data:`N_SIZES`), with box bounds
:func:`size_bounds`; :func:`anthropometric_prior` and :func:`prior_residuals` give the
calibration stage its prior ``(size − mean) / sd``.

Example:
    >>> s = UpperBodySizes()
    >>> v = sizes_to_tensor(s)
    >>> v.shape, sizes_from_tensor(v) == s
    (torch.Size([29]), True)
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass as std_dataclass
from typing import Annotated

import numpy as np
import torch
from pydantic import Field
from pydantic.dataclasses import dataclass

from armtrack.checks import as_float_tensor, check_finite, check_last_dims
from armtrack.config import STRICT
from armtrack.tracker.fitting.body import ArmBody

__all__ = [
    "N_SIZES",
    "SIZE_NAMES",
    "AnthropometricPrior",
    "UpperBodySizes",
    "anthropometric_prior",
    "as_size_tensor",
    "prior_residuals",
    "size_bounds",
    "size_index",
    "size_measures",
    "sizes_from_tensor",
    "sizes_to_tensor",
]

Mm = Annotated[float, Field(gt=0.0)]
"""A strictly positive length in millimetres."""
Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
Size3 = tuple[Mm, Mm, Mm]


@dataclass(config=STRICT)
class UpperBodySizes:
    """Sizes of the upper body, mm, positions in the thorax frame (X forward, Y up, Z right)."""

    torso_centre_mm: Vec2 = (-50.0, -230.0)
    """Centre ``(X, Y)`` of the torso ellipsoid (``Z = 0``), mm from IJ."""
    torso_semi_axes_mm: Size3 = (105.0, 270.0, 150.0)
    """Torso ellipsoid semi-axes along X (depth), Y (height) and Z (half width), mm."""
    girdle_centre_mm: Vec2 = (-40.0, -45.0)
    """Centre ``(X, Y)`` of the shoulder-girdle capsule, whose axis runs along Z, mm."""
    girdle_half_length_mm: Mm = 150.0
    """Half length of the girdle capsule's axis, mm."""
    girdle_radius_mm: Mm = 55.0
    """Girdle capsule radius, mm."""
    neck_base_mm: Vec2 = (-35.0, -10.0)
    """Bottom ``(X, Y)`` of the neck capsule's axis, which runs up (+Y), mm."""
    neck_length_mm: Mm = 130.0
    """Length of the neck capsule's axis, mm."""
    neck_radius_mm: Mm = 55.0
    """Neck capsule radius, mm."""
    head_centre_mm: Vec2 = (-10.0, 230.0)
    """Centre ``(X, Y)`` of the head sphere, mm."""
    head_radius_mm: Mm = 100.0
    """Head sphere radius, mm."""
    right_shoulder_mm: Vec3 = (-40.0, -50.0, 180.0)
    """Right glenohumeral centre in the thorax frame, mm from IJ (``Z > 0``)."""
    left_shoulder_mm: Vec3 = (-40.0, -50.0, -180.0)
    """Left glenohumeral centre in the thorax frame, mm from IJ (``Z < 0``)."""
    upper_arm_length_mm: Mm = 300.0
    """Shoulder → elbow centre distance, mm (both arms)."""
    upper_arm_radius_mm: Mm = 45.0
    """Upper-arm capsule radius, mm."""
    forearm_length_mm: Mm = 260.0
    """Elbow → wrist centre distance, mm."""
    forearm_radius_mm: Mm = 35.0
    """Forearm capsule radius, mm."""
    hand_length_mm: Mm = 180.0
    """Hand slab length from the wrist centre to the fingertips (hand ``+x``), mm."""
    hand_width_mm: Mm = 85.0
    """Hand slab width (hand ``z``), mm; at least the thickness."""
    hand_thickness_mm: Mm = 30.0
    """Hand slab thickness (hand ``y``), mm; the diameter of its rounded edges."""

    def __post_init__(self) -> None:
        t = self.hand_thickness_mm
        if self.hand_length_mm < t or self.hand_width_mm < t:
            raise ValueError(
                f"hand: expected length and width at least the thickness ({t:g} mm), got length "
                f"{self.hand_length_mm:g} mm and width {self.hand_width_mm:g} mm; thin the hand"
            )
        if not (self.right_shoulder_mm[2] > 0.0 > self.left_shoulder_mm[2]):
            raise ValueError(
                f"shoulders: expected the right one at Z > 0 and the left one at Z < 0 (ISB "
                f"thorax frame, Z right), got right Z = {self.right_shoulder_mm[2]:g}, left Z = "
                f"{self.left_shoulder_mm[2]:g}; swap them or flip the sign of Z"
            )

    @classmethod
    def from_arm_body(cls, body: ArmBody) -> UpperBodySizes:
        """The sizes of a single-arm :class:`armtrack.tracker.fitting.body.ArmBody`: the left
        shoulder mirrored from the right one, the hand slab spanning the hand ellipsoid's
        length (wrist to tip) and cross-section (no head in ``body``: the defaults)."""
        t, h = body.torso, body.head
        sx, sy, sz = body.hand.semi_axes_mm
        thick = 2.0 * sy
        sh = body.shoulder_offset_mm
        head = {}
        if h is not None:
            head = {
                "neck_base_mm": h.neck_base_mm[:2],
                "neck_length_mm": h.neck_length_mm,
                "neck_radius_mm": h.neck_radius_mm,
                "head_centre_mm": h.head_centre_mm[:2],
                "head_radius_mm": h.head_radius_mm,
            }
        return cls(
            torso_centre_mm=t.centre_mm[:2],
            torso_semi_axes_mm=t.semi_axes_mm,
            girdle_centre_mm=t.girdle_centre_mm[:2],
            girdle_half_length_mm=t.girdle_half_length_mm,
            girdle_radius_mm=t.girdle_radius_mm,
            right_shoulder_mm=sh,
            left_shoulder_mm=(sh[0], sh[1], -sh[2]),
            upper_arm_length_mm=body.upper_arm.length_mm,
            upper_arm_radius_mm=body.upper_arm.radius_mm,
            forearm_length_mm=body.forearm.length_mm,
            forearm_radius_mm=body.forearm.radius_mm,
            hand_length_mm=body.hand.offset_mm + sx,
            hand_width_mm=max(2.0 * sz, thick),
            hand_thickness_mm=thick,
            **head,
        )


#: The fields of :class:`UpperBodySizes` in vector order, with their component suffixes.
_LAYOUT: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("torso_centre_mm", ("x", "y")),
    ("torso_semi_axes_mm", ("x", "y", "z")),
    ("girdle_centre_mm", ("x", "y")),
    ("girdle_half_length_mm", ("",)),
    ("girdle_radius_mm", ("",)),
    ("neck_base_mm", ("x", "y")),
    ("neck_length_mm", ("",)),
    ("neck_radius_mm", ("",)),
    ("head_centre_mm", ("x", "y")),
    ("head_radius_mm", ("",)),
    ("right_shoulder_mm", ("x", "y", "z")),
    ("left_shoulder_mm", ("x", "y", "z")),
    ("upper_arm_length_mm", ("",)),
    ("upper_arm_radius_mm", ("",)),
    ("forearm_length_mm", ("",)),
    ("forearm_radius_mm", ("",)),
    ("hand_length_mm", ("",)),
    ("hand_width_mm", ("",)),
    ("hand_thickness_mm", ("",)),
)
#: Names of the size vector's entries, e.g. ``"torso_semi_axes_mm.y"`` or ``"hand_width_mm"``.
SIZE_NAMES: tuple[str, ...] = tuple(f"{f}.{c}" if c else f for f, comps in _LAYOUT for c in comps)
N_SIZES = len(SIZE_NAMES)

#: Box bounds (mm) of each entry of the size vector: wide adult ranges, a guard for the optimiser
#: (inside them every :class:`UpperBodySizes` rule holds: right Z > 0 > left Z, a flat hand).
_BOUNDS: dict[str, tuple[float, float]] = {
    "torso_centre_mm.x": (-150.0, 50.0),
    "torso_centre_mm.y": (-400.0, -100.0),
    "torso_semi_axes_mm.x": (60.0, 200.0),
    "torso_semi_axes_mm.y": (150.0, 400.0),
    "torso_semi_axes_mm.z": (90.0, 250.0),
    "girdle_centre_mm.x": (-120.0, 30.0),
    "girdle_centre_mm.y": (-120.0, 20.0),
    "girdle_half_length_mm": (80.0, 250.0),
    "girdle_radius_mm": (25.0, 100.0),
    "neck_base_mm.x": (-100.0, 30.0),
    "neck_base_mm.y": (-60.0, 40.0),
    "neck_length_mm": (40.0, 200.0),
    "neck_radius_mm": (25.0, 90.0),
    "head_centre_mm.x": (-100.0, 60.0),
    "head_centre_mm.y": (120.0, 350.0),
    "head_radius_mm": (60.0, 140.0),
    "right_shoulder_mm.x": (-120.0, 40.0),
    "right_shoulder_mm.y": (-150.0, 30.0),
    "right_shoulder_mm.z": (100.0, 300.0),
    "left_shoulder_mm.x": (-120.0, 40.0),
    "left_shoulder_mm.y": (-150.0, 30.0),
    "left_shoulder_mm.z": (-300.0, -100.0),
    "upper_arm_length_mm": (200.0, 420.0),
    "upper_arm_radius_mm": (20.0, 80.0),
    "forearm_length_mm": (170.0, 340.0),
    "forearm_radius_mm": (15.0, 65.0),
    "hand_length_mm": (120.0, 240.0),
    "hand_width_mm": (55.0, 120.0),
    "hand_thickness_mm": (12.0, 50.0),
}


def size_index(name: str) -> int:
    """Position of ``name`` (one of :data:`SIZE_NAMES`) in the size vector.

    Raises:
        KeyError: an unknown name; the message lists the valid ones.
    """
    try:
        return SIZE_NAMES.index(name)
    except ValueError:
        raise KeyError(f"size {name!r}: expected one of {', '.join(SIZE_NAMES)}") from None


def sizes_to_tensor(
    sizes: UpperBodySizes,
    *,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """The sizes as a vector ``(S,)`` in the order of :data:`SIZE_NAMES`, mm."""
    vals: list[float] = []
    for f, comps in _LAYOUT:
        v = getattr(sizes, f)
        vals += [float(x) for x in v] if len(comps) > 1 else [float(v)]
    return torch.tensor(vals, dtype=dtype, device=device)


def sizes_from_tensor(t: torch.Tensor | np.ndarray) -> UpperBodySizes:
    """:class:`UpperBodySizes` from a vector ``(S,)`` (the inverse of :func:`sizes_to_tensor`).

    Raises:
        ValueError: another shape, non-finite entries, or sizes that break a rule of
            :class:`UpperBodySizes` (clamp into :func:`size_bounds` first).
    """
    v = as_float_tensor(t, "sizes", dtype=torch.float64).detach().cpu()
    if tuple(v.shape) != (N_SIZES,):
        raise ValueError(
            f"sizes: expected shape ({N_SIZES},) (SIZE_NAMES order), got {tuple(v.shape)}"
        )
    check_finite(v, "sizes")
    vals = v.tolist()
    kw: dict[str, object] = {}
    i = 0
    for f, comps in _LAYOUT:
        n = len(comps)
        kw[f] = tuple(vals[i : i + n]) if n > 1 else vals[i]
        i += n
    return UpperBodySizes(**kw)  # type: ignore[arg-type]


def as_size_tensor(
    sizes: UpperBodySizes | torch.Tensor,
    *,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Sizes as a tensor ``(..., S)`` of ``dtype`` on ``device`` (a tensor keeps its graph)."""
    if isinstance(sizes, UpperBodySizes):
        return sizes_to_tensor(sizes, dtype=dtype, device=device)
    t = as_float_tensor(sizes, "sizes")
    check_last_dims(t, "sizes", (N_SIZES,), "body sizes in SIZE_NAMES order, mm")
    return t.to(dtype=dtype, device=device)


def size_bounds(
    *, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower and upper bounds ``(S,)`` of the size vector, mm (e.g. for ``torch.clamp``)."""
    lo = torch.tensor([_BOUNDS[n][0] for n in SIZE_NAMES], dtype=dtype, device=device)
    hi = torch.tensor([_BOUNDS[n][1] for n in SIZE_NAMES], dtype=dtype, device=device)
    return lo, hi


# ---------------------------------------------------------------------------------------- prior

#: Segment lengths as fractions of stature H (Winter, "Biomechanics and Motor Control of Human
#: Movement", 4th ed. 2009, Fig. 4.1, after Drillis & Contini 1966): upper arm 0.186 H, forearm
#: 0.146 H, hand 0.108 H; the glenohumeral centre's lateral offset is half the shoulder (biacromial)
#: width 0.259 H less ≈ 0.024 H from the acromion to the joint centre.
_WINTER_FRACTIONS = {
    "upper_arm_length_mm": 0.186,
    "forearm_length_mm": 0.146,
    "hand_length_mm": 0.108,
    "right_shoulder_mm.z": 0.1055,
    "left_shoulder_mm.z": -0.1055,
}
_REFERENCE_STATURE_MM = 1750.0


@std_dataclass(frozen=True)
class AnthropometricPrior:
    """A Gaussian prior over the size vector (independent entries), mm.

    Attributes:
        mean: ``(S,)`` float64 means in :data:`SIZE_NAMES` order.
        sd: ``(S,)`` float64 standard deviations (> 0).
        stature_mm: the stature the means were scaled to.
    """

    mean: np.ndarray
    sd: np.ndarray
    stature_mm: float

    def as_dict(self) -> dict[str, dict[str, float]]:
        """``{name: {"mean": …, "sd": …}}`` (JSON-friendly)."""
        return {
            n: {"mean": float(m), "sd": float(s)}
            for n, m, s in zip(SIZE_NAMES, self.mean, self.sd, strict=True)
        }


def anthropometric_prior(stature_mm: float = _REFERENCE_STATURE_MM) -> AnthropometricPrior:
    """The sizes' prior for an adult of stature ``stature_mm`` (default 1750 mm).

    Means: the arm segment lengths and the shoulders' lateral offsets are Winter's proportions of
    stature (see ``_WINTER_FRACTIONS``); every other size is the default :class:`UpperBodySizes`
    scaled by ``stature / 1750`` (geometric similarity). Standard deviations are this module's
    choices, not the source's: 7 % of the mean for the Winter lengths (the spread of the
    proportions and of an unknown stature together), 15 % for radii, 12 % for the torso, neck
    and head, and 20 mm for positions (centres, the shoulders' X and Y).

    Raises:
        ValueError: a stature outside 1200–2200 mm.
    """
    if not 1200.0 <= stature_mm <= 2200.0:
        raise ValueError(
            f"stature_mm: expected an adult stature in 1200–2200 mm, got {stature_mm:g}"
        )
    scale = stature_mm / _REFERENCE_STATURE_MM
    base = sizes_to_tensor(UpperBodySizes()).numpy() * scale
    mean = base.copy()
    sd = np.empty(N_SIZES)
    for i, n in enumerate(SIZE_NAMES):
        if n in _WINTER_FRACTIONS:
            mean[i] = _WINTER_FRACTIONS[n] * stature_mm
            sd[i] = 0.07 * abs(mean[i])
        elif "." in n and not n.startswith("torso_semi_axes"):
            sd[i] = 20.0
        elif "radius" in n or "thickness" in n or "width" in n:
            sd[i] = 0.15 * mean[i]
        else:
            sd[i] = 0.12 * mean[i]
    return AnthropometricPrior(mean=mean, sd=sd, stature_mm=float(stature_mm))


def prior_residuals(sizes: torch.Tensor, prior: AnthropometricPrior) -> torch.Tensor:
    """Residuals ``(size − mean) / sd`` ``(..., S)`` of size vectors ``(..., S)`` (differentiable);
    their squared sum is the prior's negative log-likelihood up to a constant, times 2."""
    s = as_size_tensor(sizes, dtype=sizes.dtype, device=sizes.device)
    mean = torch.as_tensor(prior.mean, dtype=s.dtype, device=s.device)
    sd = torch.as_tensor(prior.sd, dtype=s.dtype, device=s.device)
    return (s - mean) / sd


def size_measures(sizes: UpperBodySizes | torch.Tensor) -> dict[str, float]:
    """Named body measures, mm, that a rendered body's truth can state without sharing this
    model's primitives: segment lengths, the hand's length and width, and the shoulder breadth
    (distance between the glenohumeral centres). The metrics compare these
    (:func:`armtrack.tracker.fitting.upper_metrics.size_errors`)."""
    s = sizes if isinstance(sizes, UpperBodySizes) else sizes_from_tensor(sizes)
    r, lft = np.asarray(s.right_shoulder_mm), np.asarray(s.left_shoulder_mm)
    return {
        "upper_arm_length_mm": float(s.upper_arm_length_mm),
        "forearm_length_mm": float(s.forearm_length_mm),
        "hand_length_mm": float(s.hand_length_mm),
        "hand_width_mm": float(s.hand_width_mm),
        "shoulder_breadth_mm": float(math.dist(r, lft)),
    }


def _field_names() -> set[str]:
    return {f.name for f in dataclasses.fields(UpperBodySizes)}


if _field_names() != {f for f, _ in _LAYOUT}:  # pragma: no cover - a guard for later edits
    raise RuntimeError("upper_body: _LAYOUT does not list every field of UpperBodySizes")
