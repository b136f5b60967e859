"""Shoulder frames from markers (Herda et al., §3.3) in a lab or ISB thorax reference.

Coordinate conventions, written down once
-----------------------------------------
Reference frame (the frame the shoulder rotation is expressed in):

* ``"isb"`` — the ISB thorax frame (Wu et al. 2005), used when IJ, PX, C7 and T8 are all given:
  origin IJ; **Y up** (from the midpoint of PX–T8 to the midpoint of IJ–C7); **Z right**, normal
  to the plane IJ, C7, mid(PX, T8); **X forward** = Y × Z.
* ``"lab"`` — the recording's own axes (the paper's setting, where a fixed reference marker such
  as ``neck`` only anchors the origin). A model fitted in the lab frame is only comparable to
  poses measured in the same lab axes.

Shoulder frame (right arm; columns of ``R``, expressed in the reference frame):

* ``a1`` — along the upper arm, shoulder → elbow;
* ``a2`` — normal of the shoulder–elbow–wrist plane, ``a1 × (wrist − elbow)`` normalised:
  the elbow's hinge axis, so that flexion is a positive rotation of the forearm about ``a2``;
* ``a3 = a1 × a2``.

So in the shoulder's local frame the upper arm is ``+x``, the hinge axis ``+y`` and the forearm
direction for flexion ``β`` is ``(cos β, 0, −sin β)``. With the arm hanging (``a1 = −Y``) and the
forearm pointing forward (``β = 90°``), ``R = [−Y, Z, −X]``; this is ``REST_ROTATION``.

Left arms are mirrored across the sagittal plane (the reference's lateral axis, Z for ISB, is
negated) before the right-arm construction, so left and right models are directly comparable.

Markers are ``(frames, 3)`` arrays in any length unit (rotations are unit-free). Frames where a
needed marker is missing (NaN), a segment has zero length, or the elbow is nearly straight (the
plane, hence the twist, is undefined) are dropped and counted with their reason.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import torch

from armtrack.checks import as_float_tensor, check_last_dims
from armtrack.limits.rotations import REST_ROTATION, matrix_to_quaternion

__all__ = [
    "REST_ROTATION",
    "THORAX_MARKERS",
    "ShoulderFrames",
    "frames_from_markers",
    "mirror_markers",
    "thorax_frame",
]

THORAX_MARKERS = ("IJ", "PX", "C7", "T8")
REQUIRED_MARKERS = ("shoulder", "elbow", "wrist")


@dataclass(frozen=True)
class ShoulderFrames:
    """Shoulder orientations of the frames that could be evaluated.

    Attributes:
        rotations: ``(n, 3, 3)`` float64, shoulder frame in the reference frame (valid frames).
        quaternions: ``(n, 4)`` float64, the same as (w, x, y, z), canonical sign ``w >= 0``
            (not yet made sign-consistent as a field; see :func:`armtrack.limits.rotations.sign_consistent`).
        frame_index: ``(n,)`` int64, index of each valid frame in the input.
        elbow_flexion_deg: ``(frames,)`` float64 for every input frame (NaN where undefined).
        valid: ``(frames,)`` bool.
        reasons: for every input frame, ``""`` when valid, else why it was dropped.
        reference: ``"isb"`` or ``"lab"`` (for the hip also ``"skeleton"``: :mod:`armtrack.limits.joints`).
        side: ``"right"`` or ``"left"`` (left arms are mirrored into the right-arm convention).
        drop_counts: reason → how many frames were dropped for it.
        joint: ``"shoulder"`` or ``"hip"`` (whose ``elbow_flexion_deg`` holds the knee flexion).
    """

    rotations: torch.Tensor
    quaternions: torch.Tensor
    frame_index: torch.Tensor
    elbow_flexion_deg: torch.Tensor
    valid: torch.Tensor
    reasons: list[str]
    reference: str
    side: str
    drop_counts: dict[str, int] = field(default_factory=dict)
    joint: str = "shoulder"

    @property
    def n_frames(self) -> int:
        return len(self.reasons)

    def report(self) -> dict[str, object]:
        """A JSON-friendly summary: frames in, frames used, drops by reason."""
        return {
            "frames": self.n_frames,
            "used": int(self.valid.sum()),
            "dropped": self.n_frames - int(self.valid.sum()),
            "dropped_by_reason": dict(self.drop_counts),
            "reference": self.reference,
            "side": self.side,
        }


def unit_and_norm(v: torch.Tensor, eps: float) -> tuple[torch.Tensor, torch.Tensor]:
    n = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    return v / n.clamp_min(eps), n[..., 0]


def marker_array(markers: Mapping[str, object], name: str, n: int | None) -> torch.Tensor:
    """``markers[name]`` as a checked ``(frames, 3)`` float64 tensor (``n`` frames if given)."""
    t = as_float_tensor(markers[name], f"markers[{name!r}]", dtype=torch.float64)
    check_last_dims(t, f"markers[{name!r}]", (3,), "marker positions, one row per frame")
    if t.ndim != 2:
        raise ValueError(f"markers[{name!r}]: expected shape (frames, 3), got {tuple(t.shape)}")
    if n is not None and t.shape[0] != n:
        raise ValueError(
            f"markers[{name!r}]: expected {n} frames like the other markers, got {t.shape[0]}"
        )
    return t


def mirror_markers(markers: Mapping[str, object], lateral_axis: int = 2) -> dict[str, torch.Tensor]:
    """Reflect every marker across the plane normal to ``lateral_axis`` (left ↔ right arm)."""
    out = {}
    for k, v in markers.items():
        t = as_float_tensor(v, f"markers[{k!r}]", dtype=torch.float64).clone()
        t[..., lateral_axis] = -t[..., lateral_axis]
        out[k] = t
    return out


def gather_markers(
    markers: Mapping[str, object],
    names: Sequence[str],
    *,
    side: str,
    lateral_axis: int,
    label: Callable[[str], str] = str,
) -> tuple[dict[str, torch.Tensor], list[str], torch.Tensor]:
    """The markers ``names`` as ``(frames, 3)`` float64 (left sides mirrored into the right-side
    convention), with the frames where any is missing.

    Returns:
        ``(markers, reasons, missing)``: the checked markers; per frame ``""`` or ``"missing
        marker NAME"`` (the first missing one, named by ``label``); a ``(frames,)`` bool mask.

    Raises:
        ValueError: a marker that is not ``(frames, 3)``, or frame counts that differ.
    """
    n = None
    mk: dict[str, torch.Tensor] = {}
    for name in names:
        mk[name] = marker_array(markers, name, n)
        n = mk[name].shape[0]
    if side == "left":
        # Any reflection of the whole scene works with ISB (the thorax frame is rebuilt from the
        # reflected markers, so the result is the mirror image across the thorax's sagittal
        # plane); in the lab frame the reflection must be across the lab's sagittal plane.
        mk = mirror_markers(mk, lateral_axis)
    n = int(n or 0)
    reasons = [""] * n
    missing = torch.zeros(n, dtype=torch.bool)
    for name in names:
        bad = ~torch.isfinite(mk[name]).all(-1)
        for i in torch.nonzero(bad & ~missing).flatten().tolist():
            reasons[i] = f"missing marker {label(name)}"
        missing |= bad
    return mk, reasons, missing


def assemble_frames(
    rot: torch.Tensor,
    flex_deg: torch.Tensor,
    reasons: list[str],
    missing: torch.Tensor,
    checks: Sequence[tuple[torch.Tensor, str]],
    *,
    reference: str,
    side: str,
    joint: str = "shoulder",
) -> ShoulderFrames:
    """The :class:`ShoulderFrames` of one joint from its per-frame rotations ``(n, 3, 3)`` and
    flexion ``(n,)`` (degrees; NaN where ``missing``).

    ``reasons`` holds the missing-marker reasons of :func:`gather_markers`; every other frame
    is dropped for the first of ``checks`` — ``(mask (n,), reason)`` in priority order — that
    holds for it, and kept when none does.
    """
    flex_deg = torch.where(missing, torch.full_like(flex_deg, math.nan), flex_deg)
    reasons = list(reasons)
    for i in range(len(reasons)):
        if missing[i]:
            continue
        for mask, reason in checks:
            if mask[i]:
                reasons[i] = reason
                break
    valid = torch.tensor([r == "" for r in reasons], dtype=torch.bool)
    idx = torch.nonzero(valid).flatten()
    rot_v = rot[idx]
    quat_v = matrix_to_quaternion(rot_v) if len(idx) else torch.zeros(0, 4, dtype=torch.float64)
    return ShoulderFrames(
        rotations=rot_v,
        quaternions=quat_v,
        frame_index=idx,
        elbow_flexion_deg=flex_deg,
        valid=valid,
        reasons=reasons,
        reference=reference,
        side=side,
        drop_counts=dict(Counter(r for r in reasons if r)),
        joint=joint,
    )


def thorax_frame(
    ij: torch.Tensor, px: torch.Tensor, c7: torch.Tensor, t8: torch.Tensor
) -> torch.Tensor:
    """ISB thorax frames ``(..., 3, 3)`` (columns X forward, Y up, Z right) from ``(..., 3)`` markers.

    Degenerate frames (coincident markers) come back as NaN.
    """
    eps = 1e-9
    upper, lower = 0.5 * (ij + c7), 0.5 * (px + t8)
    y, ny = unit_and_norm(upper - lower, eps)
    n = torch.linalg.cross(c7 - ij, lower - ij, dim=-1)
    z = n - (n * y).sum(-1, keepdim=True) * y
    z, nz = unit_and_norm(z, eps)
    x = torch.linalg.cross(y, z, dim=-1)
    frame = torch.stack((x, y, z), dim=-1)
    bad = (ny < eps) | (nz < eps)
    return torch.where(bad[..., None, None], torch.full_like(frame, math.nan), frame)


def frames_from_markers(
    markers: Mapping[str, object],
    *,
    side: Literal["right", "left"] = "right",
    reference: Literal["auto", "isb", "lab"] = "auto",
    min_elbow_flexion_deg: float = 20.0,
    lateral_axis: int = 2,
) -> ShoulderFrames:
    """Shoulder frames from shoulder, elbow and wrist markers (and optionally thorax markers).

    Args:
        markers: name → ``(frames, 3)`` positions (any unit; NaN = missing). Needs ``shoulder``,
            ``elbow``, ``wrist``; ``IJ``, ``PX``, ``C7``, ``T8`` for the ISB thorax reference.
        side: ``"left"`` mirrors the markers across the sagittal plane first.
        reference: ``"isb"`` requires thorax markers, ``"lab"`` ignores them, ``"auto"`` uses ISB
            when all four are present.
        min_elbow_flexion_deg: frames whose elbow flexion is below this are dropped (the
            shoulder–elbow–wrist plane, and so the twist, is unreliable near a straight arm).
        lateral_axis: for ``side="left"`` in the lab frame, the lab axis pointing to the side.

    Returns:
        :class:`ShoulderFrames`, with the dropped frames counted by reason.

    Raises:
        ValueError: a required marker is absent, shapes disagree, or an argument is out of range.

    Example:
        >>> m = {"shoulder": [[0.0, 0.0, 0.0]], "elbow": [[0.0, -300.0, 0.0]], "wrist": [[250.0, -300.0, 0.0]]}
        >>> f = frames_from_markers(m, reference="lab")
        >>> bool(torch.allclose(f.rotations[0], REST_ROTATION))
        True
    """
    if side not in ("right", "left"):
        raise ValueError(f"side: expected 'right' or 'left', got {side!r}")
    if reference not in ("auto", "isb", "lab"):
        raise ValueError(f"reference: expected 'auto', 'isb' or 'lab', got {reference!r}")
    if not 0.0 <= min_elbow_flexion_deg < 180.0:
        raise ValueError(
            f"min_elbow_flexion_deg: expected a value in [0, 180), got {min_elbow_flexion_deg}"
        )
    missing = [m for m in REQUIRED_MARKERS if m not in markers]
    if missing:
        raise ValueError(
            f"markers: missing {', '.join(missing)} (have: {', '.join(sorted(markers)) or 'none'}); "
            f"map your labels to shoulder/elbow/wrist with a marker set (--markerset)"
        )
    has_thorax = all(m in markers for m in THORAX_MARKERS)
    if reference == "isb" and not has_thorax:
        lack = [m for m in THORAX_MARKERS if m not in markers]
        raise ValueError(f"reference='isb' needs markers IJ, PX, C7, T8; missing {', '.join(lack)}")
    use_isb = has_thorax and reference != "lab"

    names = list(REQUIRED_MARKERS) + (list(THORAX_MARKERS) if use_isb else [])
    mk, reasons, missing_mask = gather_markers(markers, names, side=side, lateral_axis=lateral_axis)
    n = len(reasons)

    s, e, w = mk["shoulder"], mk["elbow"], mk["wrist"]
    eps = 1e-9
    a1, n_upper = unit_and_norm(e - s, eps)
    fore, n_fore = unit_and_norm(w - e, eps)
    cos_flex = (a1 * fore).sum(-1).clamp(-1.0, 1.0)
    flex_deg = torch.rad2deg(torch.acos(cos_flex))
    a2, n_normal = unit_and_norm(torch.linalg.cross(a1, fore, dim=-1), eps)
    a3 = torch.linalg.cross(a1, a2, dim=-1)
    rot = torch.stack((a1, a2, a3), dim=-1)

    if use_isb:
        thx = thorax_frame(mk["IJ"], mk["PX"], mk["C7"], mk["T8"])
        degenerate_thorax = ~torch.isfinite(thx).all(dim=(-1, -2))
        rot = thx.transpose(-1, -2) @ rot
    else:
        degenerate_thorax = torch.zeros(n, dtype=torch.bool)

    return assemble_frames(
        rot,
        flex_deg,
        reasons,
        missing_mask,
        [
            ((n_upper < eps) | (n_fore < eps), "degenerate: shoulder, elbow and wrist coincide"),
            (degenerate_thorax, "degenerate thorax frame (IJ, PX, C7, T8 collinear)"),
            (
                flex_deg < min_elbow_flexion_deg,
                f"elbow nearly straight (flexion < {min_elbow_flexion_deg:g}°)",
            ),
            (n_normal < eps, "degenerate: shoulder, elbow and wrist collinear"),
        ],
        reference="isb" if use_isb else "lab",
        side=side,
    )
