"""Every ball-and-socket joint: hip frames from markers, and the registry of joints.

The shoulder's frames are :func:`armtrack.limits.frames.frames_from_markers`; this module adds the
hip, and :func:`joint_frames` / :func:`joint_reading` pick by joint name (:data:`JOINTS`), so
fitting, checking and model files work the same for every joint.

Hip conventions, written down once
----------------------------------
Reference frame (the frame the hip rotation is expressed in):

* ``"isb"`` — the ISB pelvis frame (Wu et al. 2002, J Biomech 35:543–548), used when the four
  pelvis markers ``RASIS``, ``LASIS``, ``RPSIS``, ``LPSIS`` are given: **Z right**, along
  LASIS → RASIS; **X forward**, in the plane of the two ASIS and the PSIS midpoint, normal to Z;
  **Y up** = Z × X. Origin: the hip joint centre (rotations do not depend on it).
* ``"skeleton"`` — for skeletons without pelvis markers (BVH): **Z right** along LHJC → RHJC,
  **Y up** towards the ``pelvis`` point (the root joint) normal to Z, **X forward** = Y × Z. It is
  rigid with the pelvis but tilted against ISB by the skeleton's own (constant) pelvis geometry.
* ``"lab"`` — the recording's own axes.

Hip joint centre: the ``RHJC`` / ``LHJC`` marker where one is given; otherwise estimated from the
pelvis markers by the regression of Harrington et al. (2007, J Biomech 40:595–602), in the ISB
pelvis frame with origin at the ASIS midpoint, ``PW`` the inter-ASIS distance and ``PD`` the
distance between the ASIS and PSIS midpoints (mm): ``x = −0.24 PD − 9.9``, ``y = −0.30 PW − 10.9``,
``z = ±(0.33 PW + 7.3)`` (+ right). Bell et al. (1990, J Biomech 23:617–621) is available as
``hjc="bell"``: ``x = −0.19 PW``, ``y = −0.30 PW``, ``z = ±0.36 PW``. Markers are in millimetres
(as :func:`armtrack.limits.io.read_markers` gives them): Harrington's constants are in mm.

Thigh frame (right hip; columns of ``R``, the ISB femur axes, from hip, knee and ankle):

* ``y`` — along the thigh, knee → hip centre (up when standing);
* ``z = y × (ankle − knee)`` normalised — the normal of the hip–knee–ankle plane, the knee's
  hinge axis, pointing right for a normally flexed right knee;
* ``x = y × z`` — forward.

So standing with the knee slightly flexed, the hip rotation is about the identity. Near a
straight knee the hip–knee–ankle plane, and with it the thigh's rotation about its own axis, is
undefined (the analogue of the straight elbow): frames whose knee flexion is below
``min_knee_flexion_deg`` are dropped and counted. A hyperextended knee would flip ``z``; it stays
below any sensible threshold.

Left hips are mirrored into the right-hip convention with
:func:`armtrack.limits.frames.mirror_markers` and their markers renamed left ↔ right (``LASIS`` ↔
``RASIS``, …): the reflected left leg is a right leg, so left and right models compare directly.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import torch

from armtrack.errors import InputError
from armtrack.limits.frames import (
    ShoulderFrames,
    assemble_frames,
    frames_from_markers,
    gather_markers,
    unit_and_norm,
)
from armtrack.limits.io.markerset import HIP_MARKERS, MarkerSet, load_markerset

__all__ = [
    "HJC_METHODS",
    "JOINTS",
    "hip_centres",
    "hip_frames_from_markers",
    "joint_frames",
    "joint_reading",
    "pelvis_frame",
    "resolve_joint",
    "skeleton_pelvis_frame",
]

#: The joints a model can be fitted for.
JOINTS = ("shoulder", "hip")

#: Hip-centre regressions: (x, y, z) = (a·PD + b·PW + c) per axis, mm, right hip (z > 0).
HJC_METHODS: dict[str, tuple[tuple[float, float, float], ...]] = {
    "harrington": ((-0.24, 0.0, -9.9), (0.0, -0.30, -10.9), (0.0, 0.33, 7.3)),
    "bell": ((0.0, -0.19, 0.0), (0.0, -0.30, 0.0), (0.0, 0.36, 0.0)),
}

PELVIS_MARKERS = ("RASIS", "LASIS", "RPSIS", "LPSIS")
_SWAP = {"RASIS": "LASIS", "RPSIS": "LPSIS", "RHJC": "LHJC"}
_SWAP.update({v: k for k, v in _SWAP.items()})
_EPS = 1e-9


def resolve_joint(joint: str | None, bvh_joint: str | None = None) -> tuple[str, str | None]:
    """``(anatomical joint, BVH joint name)`` from the ``--joint`` and ``--bvh-joint`` options.

    ``joint`` is ``"shoulder"`` (default) or ``"hip"``; any other name is taken, as before, as
    the BVH joint at the top of the shoulder chain (``RightShoulder``).

    Raises:
        InputError: a BVH joint name given both ways.
    """
    if joint is None or joint.strip().lower() in JOINTS:
        return (joint or "shoulder").strip().lower(), bvh_joint
    if bvh_joint is not None:
        raise InputError(
            f"--joint {joint!r}: expected {' or '.join(JOINTS)} when --bvh-joint is given"
        )
    return "shoulder", joint


def pelvis_frame(
    rasis: torch.Tensor, lasis: torch.Tensor, rpsis: torch.Tensor, lpsis: torch.Tensor
) -> torch.Tensor:
    """ISB pelvis frames ``(..., 3, 3)`` (columns X forward, Y up, Z right) from ``(..., 3)``
    markers; degenerate frames (coincident or collinear markers) come back as NaN."""
    z, nz = unit_and_norm(rasis - lasis, _EPS)
    fwd = 0.5 * (rasis + lasis) - 0.5 * (rpsis + lpsis)
    x, nx = unit_and_norm(fwd - (fwd * z).sum(-1, keepdim=True) * z, _EPS)
    y = torch.linalg.cross(z, x, dim=-1)
    frame = torch.stack((x, y, z), dim=-1)
    bad = (nz < _EPS) | (nx < _EPS)
    return torch.where(bad[..., None, None], torch.full_like(frame, math.nan), frame)


def skeleton_pelvis_frame(
    rhjc: torch.Tensor, lhjc: torch.Tensor, pelvis: torch.Tensor
) -> torch.Tensor:
    """Pelvis frames ``(..., 3, 3)`` (X forward, Y up, Z right) from the two hip centres and a
    pelvis point above them (a skeleton's root); NaN where degenerate."""
    z, nz = unit_and_norm(rhjc - lhjc, _EPS)
    up = pelvis - 0.5 * (rhjc + lhjc)
    y, ny = unit_and_norm(up - (up * z).sum(-1, keepdim=True) * z, _EPS)
    x = torch.linalg.cross(y, z, dim=-1)
    frame = torch.stack((x, y, z), dim=-1)
    bad = (nz < _EPS) | (ny < _EPS)
    return torch.where(bad[..., None, None], torch.full_like(frame, math.nan), frame)


def hip_centres(
    rasis: torch.Tensor,
    lasis: torch.Tensor,
    rpsis: torch.Tensor,
    lpsis: torch.Tensor,
    method: str = "harrington",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Right and left hip joint centres ``(..., 3)`` (mm) estimated from the pelvis markers (mm).

    ``method``: ``"harrington"`` (Harrington et al. 2007, width and depth) or ``"bell"`` (Bell
    et al. 1990); see the module docstring for the equations.

    Example:
        >>> t = lambda *v: torch.tensor([v], dtype=torch.float64)
        >>> r, l = hip_centres(t(0, 0, 120), t(0, 0, -120), t(-150, 0, 40), t(-150, 0, -40))
        >>> [round(v, 1) for v in r[0].tolist()], [round(v, 1) for v in l[0].tolist()]
        ([-45.9, -82.9, 86.5], [-45.9, -82.9, -86.5])
    """
    if method not in HJC_METHODS:
        raise ValueError(f"hjc: expected one of {', '.join(HJC_METHODS)}, got {method!r}")
    frame = pelvis_frame(rasis, lasis, rpsis, lpsis)
    mid_asis = 0.5 * (rasis + lasis)
    pw = torch.linalg.vector_norm(rasis - lasis, dim=-1)
    pd = torch.linalg.vector_norm(mid_asis - 0.5 * (rpsis + lpsis), dim=-1)
    local = torch.stack([a * pd + b * pw + c for a, b, c in HJC_METHODS[method]], dim=-1)
    mirror = torch.tensor([1.0, 1.0, -1.0], dtype=local.dtype)
    right = mid_asis + (frame @ local[..., None])[..., 0]
    left = mid_asis + (frame @ (local * mirror)[..., None])[..., 0]
    return right, left


def _reference(markers: Mapping[str, object], reference: str) -> str:
    has_isb = all(m in markers for m in PELVIS_MARKERS)
    has_skel = all(m in markers for m in ("RHJC", "LHJC", "pelvis"))
    if reference == "isb" and not has_isb:
        lack = [m for m in PELVIS_MARKERS if m not in markers]
        raise ValueError(
            f"reference='isb' for the hip needs markers RASIS, LASIS, RPSIS, LPSIS; missing "
            f"{', '.join(lack)} (map them with --markerset, or --set reference=lab)"
        )
    if reference == "lab":
        return "lab"
    return "isb" if has_isb else "skeleton" if has_skel else "lab"


def hip_frames_from_markers(
    markers: Mapping[str, object],
    *,
    side: Literal["right", "left"] = "right",
    reference: Literal["auto", "isb", "lab"] = "auto",
    min_knee_flexion_deg: float = 10.0,
    lateral_axis: int = 2,
    hjc: str = "harrington",
) -> ShoulderFrames:
    """Hip frames (the thigh in the pelvis frame) from pelvis, knee and ankle markers.

    Args:
        markers: name → ``(frames, 3)`` positions in mm (NaN = missing): ``knee``, ``ankle`` of
            the side, and the pelvis: ``RASIS``, ``LASIS``, ``RPSIS``, ``LPSIS`` (ISB reference;
            the side's ``RHJC`` / ``LHJC`` if given, else the regression), or ``RHJC``, ``LHJC``,
            ``pelvis`` (skeleton reference).
        side: ``"left"`` mirrors the markers and renames them left ↔ right first.
        reference: ``"isb"`` requires the four pelvis markers, ``"lab"`` ignores the pelvis
            frame, ``"auto"`` takes ISB, else skeleton, else lab.
        min_knee_flexion_deg: frames with less knee flexion are dropped (see the module docstring).
        lateral_axis: for ``side="left"`` in the lab frame, the lab axis pointing to the side.
        hjc: the hip-centre regression where no hip-centre marker is given.

    Returns:
        :class:`armtrack.limits.frames.ShoulderFrames` with ``joint="hip"``; its
        ``elbow_flexion_deg`` holds the knee flexion.

    Raises:
        ValueError: a required marker is absent, shapes disagree, or an argument is out of range.

    Example:
        >>> t = lambda *v: torch.tensor([v], dtype=torch.float64)
        >>> m = {"RASIS": t(0, 0, 120), "LASIS": t(0, 0, -120), "RPSIS": t(-150, 0, 40),
        ...      "LPSIS": t(-150, 0, -40), "knee": t(-45.9, -480, 86.5), "ankle": t(-150, -880, 86.5)}
        >>> f = hip_frames_from_markers(m)
        >>> f.reference, f.joint, [round(v, 2) for v in f.quaternions[0].tolist()]
        ('isb', 'hip', [1.0, 0.0, 0.0, 0.0])
    """
    if side not in ("right", "left"):
        raise ValueError(f"side: expected 'right' or 'left', got {side!r}")
    if reference not in ("auto", "isb", "lab"):
        raise ValueError(f"reference: expected 'auto', 'isb' or 'lab', got {reference!r}")
    if not 0.0 <= min_knee_flexion_deg < 180.0:
        raise ValueError(
            f"min_knee_flexion_deg: expected a value in [0, 180), got {min_knee_flexion_deg}"
        )
    if hjc not in HJC_METHODS:
        raise ValueError(f"hjc: expected one of {', '.join(HJC_METHODS)}, got {hjc!r}")
    if side == "left":
        markers = {_SWAP.get(k, k): v for k, v in markers.items()}
    missing = [m for m in ("knee", "ankle") if m not in markers]
    ref = _reference(markers, reference)
    centre = "RHJC" if "RHJC" in markers else None
    pelvis_names = {"isb": list(PELVIS_MARKERS), "skeleton": ["RHJC", "LHJC", "pelvis"]}
    names = ["knee", "ankle", *pelvis_names.get(ref, [])]
    if centre is None and ref != "isb":
        if not all(m in markers for m in PELVIS_MARKERS):
            missing.append(
                f"{'LHJC' if side == 'left' else 'RHJC'} (or RASIS, LASIS, RPSIS, LPSIS)"
            )
        else:
            names += [m for m in PELVIS_MARKERS if m not in names]
    elif centre is not None and centre not in names:
        names.append(centre)
    if missing:
        have = ", ".join(sorted(markers)) or "none"
        raise ValueError(
            f"markers: missing {', '.join(missing)} for the {side} hip (have: {have}); map your "
            f"labels to {', '.join(HIP_MARKERS)} with a marker set (--markerset)"
        )
    mk, reasons, gone = gather_markers(
        markers,
        names,
        side=side,
        lateral_axis=lateral_axis,
        label=(lambda m: _SWAP.get(m, m)) if side == "left" else str,
    )
    n = len(reasons)

    if ref == "isb":
        pel = pelvis_frame(*(mk[m] for m in PELVIS_MARKERS))
    elif ref == "skeleton":
        pel = skeleton_pelvis_frame(mk["RHJC"], mk["LHJC"], mk["pelvis"])
    else:
        pel = torch.eye(3, dtype=torch.float64).expand(n, 3, 3)
    hip = (
        mk[centre] if centre is not None else hip_centres(*(mk[m] for m in PELVIS_MARKERS), hjc)[0]
    )
    knee, ankle = mk["knee"], mk["ankle"]
    y, n_thigh = unit_and_norm(hip - knee, _EPS)
    shank, n_shank = unit_and_norm(ankle - knee, _EPS)
    flex_deg = torch.rad2deg(torch.acos((-y * shank).sum(-1).clamp(-1.0, 1.0)))
    z, n_normal = unit_and_norm(torch.linalg.cross(y, shank, dim=-1), _EPS)
    x = torch.linalg.cross(y, z, dim=-1)
    rot = pel.transpose(-1, -2) @ torch.stack((x, y, z), dim=-1)
    bad_pelvis = ~torch.isfinite(pel).all(dim=(-1, -2))
    return assemble_frames(
        rot,
        flex_deg,
        reasons,
        gone,
        [
            ((n_thigh < _EPS) | (n_shank < _EPS), "degenerate: hip, knee and ankle coincide"),
            (bad_pelvis, f"degenerate pelvis frame ({', '.join(pelvis_names[ref])} collinear)"),
            (
                flex_deg < min_knee_flexion_deg,
                f"knee nearly straight (flexion < {min_knee_flexion_deg:g}°)",
            ),
            (n_normal < _EPS, "degenerate: hip, knee and ankle collinear"),
        ],
        reference=ref,
        side=side,
        joint="hip",
    )


def joint_frames(
    joint: str,
    markers: Mapping[str, object],
    *,
    side: Literal["right", "left"] = "right",
    reference: Literal["auto", "isb", "lab"] = "auto",
    min_flexion_deg: float | None = None,
) -> ShoulderFrames:
    """The joint's frames from markers: :func:`frames_from_markers` for the shoulder (elbow
    threshold, default 20°), :func:`hip_frames_from_markers` for the hip (knee threshold,
    default 10°)."""
    if joint == "shoulder":
        return frames_from_markers(
            markers,
            side=side,
            reference=reference,
            min_elbow_flexion_deg=20.0 if min_flexion_deg is None else min_flexion_deg,
        )
    if joint == "hip":
        return hip_frames_from_markers(
            markers,
            side=side,
            reference=reference,
            min_knee_flexion_deg=10.0 if min_flexion_deg is None else min_flexion_deg,
        )
    raise ValueError(f"joint: expected one of {', '.join(JOINTS)}, got {joint!r}")


# ------------------------------------------------------------------------------------- reading

_BVH_HIPS = ("UpLeg", "Hip", "Thigh")


def _bvh_hip_markerset(path: Path, side: str, bvh_joint: str | None) -> MarkerSet:
    """The hip chain of a BVH skeleton as a marker set on joint names: the side's hip joint,
    its child (knee) and grandchild (ankle), the other side's hip joint and the root (pelvis)."""
    from armtrack.limits.io.bvh import parse_bvh
    from armtrack.limits.io.common import MarkerFileError

    skel = parse_bvh(path)
    fold = [nm.casefold() for nm in skel.names]

    def find(name: str) -> int | None:
        hits = [i for i, nm in enumerate(fold) if nm == name.casefold()]
        return hits[0] if len(hits) == 1 else None

    def hip_of(s: str, given: str | None) -> int:
        names = [given] if given else [f"{s.title()}{h}" for h in _BVH_HIPS]
        for nm in names:
            j = find(nm)
            if j is not None:
                return j
        real = ", ".join(nm for nm in skel.names if not nm.endswith("_End"))
        raise MarkerFileError(
            f"{path}: no {s} hip joint (looked for {', '.join(names)}); the skeleton has {real}. "
            f"Pass --bvh-joint with the {side} hip joint's name, or a --markerset mapping RHJC, "
            f"LHJC, pelvis, knee, ankle to joint names"
        )

    own = hip_of(side, bvh_joint)
    other_side = "left" if side == "right" else "right"
    other_given = None
    if bvh_joint:
        a, b = ("Right", "Left") if side == "right" else ("Left", "Right")
        other_given = skel.names[own].replace(a, b).replace(a.lower(), b.lower())
    other = hip_of(other_side, other_given)
    chain = [own]
    for what in ("knee", "ankle"):
        kids = skel.children(chain[-1])
        if not kids:
            raise MarkerFileError(
                f"{path}: joint {skel.names[chain[-1]]!r} has no child joint to serve as the "
                f"{what}; --bvh-joint must name the hip (the joint above the knee)"
            )
        chain.append(kids[0])
    root = int((skel.parents < 0).nonzero()[0][0])
    hjc = {side: own, other_side: other}
    entries = {
        "RHJC": [skel.names[hjc["right"]]],
        "LHJC": [skel.names[hjc["left"]]],
        "pelvis": [skel.names[root]],
        "knee": [skel.names[chain[1]]],
        "ankle": [skel.names[chain[2]]],
    }
    return MarkerSet(name=f"{path.name} hip chain", entries=entries)


def joint_reading(
    path: str | Path,
    joint: str,
    *,
    markerset: str | Path | Mapping[str, object] | None = None,
    side: Literal["right", "left"] = "right",
    bvh_joint: str | None = None,
) -> dict[str, Any]:
    """The ``markerset`` and ``joint`` arguments that make :func:`armtrack.limits.io.read_markers`
    (and :func:`armtrack.limits.io.read_poses`) read ``joint``'s markers from ``path``.

    For the shoulder they pass through. For the hip: a given marker set is resolved for the hip
    (only its hip entries); without one a BVH file follows its hip chain (``RightUpLeg`` /
    ``RightHip``, its child and grandchild, the other hip, the root), and other files must use
    our hip names (:data:`armtrack.limits.io.markerset.HIP_MARKERS`).

    Raises:
        InputError: an unknown joint, a BVH joint name for another file type, or a skeleton
            without a hip chain (MarkerFileError).
    """
    if joint == "shoulder":
        return {"markerset": markerset, "joint": bvh_joint}
    if joint != "hip":
        raise InputError(f"--joint: expected one of {', '.join(JOINTS)}, got {joint!r}")
    p = Path(path)
    is_bvh = p.suffix.lower() == ".bvh"
    if bvh_joint is not None and (not is_bvh or markerset is not None):
        raise InputError(
            f"--bvh-joint {bvh_joint!r}: only for a .bvh file read without --markerset "
            f"(got {p.name}{' and a marker set' if markerset is not None else ''})"
        )
    if markerset is not None:
        return {"markerset": load_markerset(markerset, side=side, joint="hip"), "joint": None}
    if is_bvh and p.is_file():
        return {"markerset": _bvh_hip_markerset(p, side, bvh_joint), "joint": None}
    direct = {k: [k] for k in HIP_MARKERS}
    return {
        "markerset": MarkerSet(name="our hip names", entries=direct, optional=HIP_MARKERS),
        "joint": None,
    }
