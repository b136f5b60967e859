"""Marker sets: which of a file's labels make our markers (:func:`apply_markerset`).

A marker set is a YAML mapping (loaded with ``yaml.safe_load``) from our marker names to file
labels. The names are per joint (:data:`JOINT_MARKERS`): for the shoulder ``shoulder``,
``elbow``, ``wrist``, ``neck``, ``IJ``, ``PX``, ``C7``, ``T8``; for the hip (:data:`HIP_MARKERS`)
the pelvis landmarks ``RASIS``, ``LASIS``, ``RPSIS``, ``LPSIS``, the hip joint centres ``RHJC``,
``LHJC`` (optional with the ASIS/PSIS: a regression estimates them), ``pelvis`` (a point of the
pelvis above the hip centres, for skeletons without pelvis markers), ``knee`` and ``ankle``::

    shoulder: RSHO
    elbow: [RELB_lat, RELB_med]   # a list means the midpoint of those markers
    right: {wrist: RWRA}          # optional right: / left: sections, chosen by ``side``
    left: {wrist: LWRA}

Top-level names apply to both sides; a ``right:`` / ``left:`` section adds to (and overrides)
them. Any other key is an error naming the key. One file may hold several joints' entries: a
set is resolved for one joint (``load_markerset(..., joint="hip")``) and keeps only that joint's
names, so a recording needs only the labels of the joint being read.

Matching a label: subject prefixes are ignored (``Subject:RELB`` and ``TakeoMonday:RELB`` both
match ``RELB``: the part after the last ``:``); when no label matches exactly, a unique
case-insensitive match is used. A midpoint is NaN in a frame where any of its markers is missing.

Built-in sets (``configs/markersets/<name>.yaml``): ``isb``, ``cmu``, ``cmu_bvh``, ``pose2sim``,
``pyomeca``.
Reading a file of any format under a marker set is :func:`armtrack.limits.io.read_markers`.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import yaml

from armtrack.limits.io.common import OUR_MARKERS, LabelledPoints, MarkerData, MarkerFileError
from armtrack.resources import config_file

__all__ = [
    "BUILTIN_MARKERSETS",
    "HIP_MARKERS",
    "JOINT_MARKERS",
    "LabelledPoints",
    "MarkerSet",
    "apply_markerset",
    "load_markerset",
]

log = logging.getLogger(__name__)

#: Names of the marker sets shipped in ``configs/markersets``.
BUILTIN_MARKERSETS = ("isb", "cmu", "cmu_bvh", "pose2sim", "pyomeca", "aberdeen")

#: Our marker names for the hip: pelvis landmarks (ISB, Wu et al. 2002), hip joint centres, a
#: pelvis point for skeletons, and the knee and ankle of the side read.
HIP_MARKERS = ("RASIS", "LASIS", "RPSIS", "LPSIS", "RHJC", "LHJC", "pelvis", "knee", "ankle")

#: Our marker names per joint (a marker set resolved for a joint keeps only these).
JOINT_MARKERS: dict[str, tuple[str, ...]] = {"shoulder": OUR_MARKERS, "hip": HIP_MARKERS}

_KNOWN = tuple(dict.fromkeys((*OUR_MARKERS, *HIP_MARKERS)))
_NEEDS = {"shoulder": "shoulder, elbow and wrist", "hip": "knee, ankle and the pelvis markers"}

_SIDES = ("right", "left")


@dataclass(frozen=True)
class MarkerSet:
    """A resolved marker set: our name → the file labels whose midpoint makes it.

    Attributes:
        name: where it came from (a built-in's name, a file path, or ``"<mapping>"``).
        entries: our name → one or more file labels (several: their midpoint).
        optional: our names that may be absent from a file (skipped instead of an error).
    """

    name: str
    entries: dict[str, list[str]]
    optional: tuple[str, ...] = ()


def _labels_of(value: object, where: str, key: str) -> list[str]:
    if isinstance(value, str) and value.strip():
        return [value.strip()]
    if isinstance(value, list) and value and all(isinstance(v, str) and v.strip() for v in value):
        return [v.strip() for v in value]
    raise MarkerFileError(
        f"{where}: {key}: expected a file label or a non-empty list of labels (their midpoint), "
        f"got {value!r}"
    )


def _entries(section: object, where: str, prefix: str = "") -> dict[str, list[str]]:
    if not isinstance(section, Mapping):
        raise MarkerFileError(
            f"{where}: {prefix or 'top level'}: expected a mapping, got {type(section).__name__}"
        )
    out: dict[str, list[str]] = {}
    for key, value in section.items():
        if prefix == "" and key in _SIDES:
            continue
        if key not in _KNOWN:
            raise MarkerFileError(
                f"{where}: unknown key '{prefix}{key}'; expected our marker names "
                f"({', '.join(_KNOWN)}) or right:/left: sections"
            )
        out[key] = _labels_of(value, where, f"{prefix}{key}")
    return out


def load_markerset(
    markerset: str | Path | Mapping[str, object] | MarkerSet,
    *,
    side: Literal["right", "left"] = "right",
    joint: str = "shoulder",
) -> MarkerSet:
    """Resolve a marker set for one side and one joint.

    Args:
        markerset: a built-in name (:data:`BUILTIN_MARKERSETS`), a YAML file path, the mapping
            itself, or an already resolved :class:`MarkerSet` (returned unchanged).
        side: which ``right:`` / ``left:`` section to use (top-level entries apply to both).
        joint: whose names to keep (:data:`JOINT_MARKERS`: ``"shoulder"`` or ``"hip"``).

    Returns:
        :class:`MarkerSet`.

    Raises:
        MarkerFileError: a missing file, invalid YAML, an unknown key or a bad value.

    Example:
        >>> load_markerset({"shoulder": "GH", "left": {"elbow": ["LE", "ME"]}}, side="left").entries
        {'shoulder': ['GH'], 'elbow': ['LE', 'ME']}
    """
    if side not in _SIDES:
        raise ValueError(f"side: expected 'right' or 'left', got {side!r}")
    if joint not in JOINT_MARKERS:
        raise ValueError(f"joint: expected one of {', '.join(JOINT_MARKERS)}, got {joint!r}")
    if isinstance(markerset, MarkerSet):
        return markerset
    if isinstance(markerset, Mapping):
        name, data = "<mapping>", markerset
    else:
        key = str(markerset)
        if isinstance(markerset, str) and key.lower() in BUILTIN_MARKERSETS:
            name = key.lower()
            text = config_file(f"markersets/{name}.yaml").read_text("utf-8")
        else:
            path = Path(markerset)
            if not path.is_file():
                raise MarkerFileError(
                    f"{path}: marker set not found; pass a built-in name "
                    f"({', '.join(BUILTIN_MARKERSETS)}) or the path of a YAML file"
                )
            try:
                name, text = str(path), path.read_text(encoding="utf-8")
            except UnicodeDecodeError as err:
                raise MarkerFileError(
                    f"{path}: not UTF-8 text ({err.reason} at byte {err.start}); save it as UTF-8"
                ) from None
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as err:
            mark = getattr(err, "problem_mark", None)
            at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
            raise MarkerFileError(
                f"{name}: not valid YAML{at}: {getattr(err, 'problem', err)}"
            ) from None
        if data is None:
            data = {}
    where = f"marker set {name}"
    entries = _entries(data, where)
    for s in _SIDES:
        if s in data and data[s] is not None:
            sec = _entries(data[s], where, prefix=f"{s}.")
            if s == side:
                entries.update(sec)
    entries = {k: v for k, v in entries.items() if k in JOINT_MARKERS[joint]}
    if not entries:
        raise MarkerFileError(
            f"{where}: no markers for side {side!r} ({joint}); map at least {_NEEDS[joint]}"
        )
    return MarkerSet(name=name, entries=entries)


def _strip(label: str) -> str:
    return label.rsplit(":", 1)[-1].strip()


def _find(label: str, file_labels: list[str]) -> tuple[int | None, str]:
    """Index of ``label`` among ``file_labels`` (or None) and, if ambiguous, why."""
    if ":" in label and label in file_labels:
        return file_labels.index(label), ""
    want = _strip(label)
    stripped = [_strip(fl) for fl in file_labels]
    for cmp in (lambda a: a, str.casefold):
        hits = [i for i, s in enumerate(stripped) if cmp(s) == cmp(want)]
        if len(hits) == 1:
            return hits[0], ""
        if len(hits) > 1:
            return None, f"{label} (ambiguous: {', '.join(file_labels[i] for i in hits)})"
    return None, label


def _short_list(labels: list[str], k: int = 30) -> str:
    shown = ", ".join(labels[:k])
    return shown + (f", … ({len(labels) - k} more)" if len(labels) > k else "")


def apply_markerset(raw: LabelledPoints, markerset: MarkerSet | None) -> MarkerData:
    """Name a file's trajectories with our markers.

    Args:
        raw: the file's labelled points.
        markerset: the set to apply; ``None`` matches our names directly against the labels
            (prefix and case ignored) and needs at least ``shoulder``, ``elbow`` and ``wrist``.

    Returns:
        :class:`MarkerData` with our names only (a list entry becomes the midpoint).

    Raises:
        MarkerFileError: labels the set asks for are not in the file (all of them named, with the
            file and the labels it has).

    Example:
        >>> pts = np.array([[[0.0, 0, 0], [10, 0, 0], [0, 20, 0]]])
        >>> raw = LabelledPoints(["S:GH", "S:LE", "S:ME"], pts, np.array([1]), 100.0, "x.c3d", "mm")
        >>> d = apply_markerset(raw, MarkerSet("demo", {"shoulder": ["GH"], "elbow": ["le", "ME"]}))
        >>> d.markers["elbow"].tolist(), d.labels["elbow"]
        ([[5.0, 10.0, 0.0]], ['S:LE', 'S:ME'])
    """
    direct = markerset is None
    entries = {k: [k] for k in OUR_MARKERS} if direct else markerset.entries
    markers: dict[str, np.ndarray] = {}
    used: dict[str, list[str]] = {}
    missing: list[str] = []
    for ours, wanted in entries.items():
        idx: list[int] = []
        for label in wanted:
            i, why = _find(label, raw.labels)
            if i is None:
                if ours in (() if direct else markerset.optional) and "ambiguous" not in why:
                    continue
                if not direct or "ambiguous" in why:
                    missing.append(f"{why} (for {ours})")
            else:
                idx.append(i)
        if len(idx) == len(wanted):
            markers[ours] = raw.points[:, idx, :].mean(axis=1)  # NaN in any → NaN (a midpoint)
            used[ours] = [raw.labels[i] for i in idx]
    if direct:
        lack = [m for m in OUR_MARKERS[:3] if m not in markers]
        if lack or missing:
            raise MarkerFileError(
                f"{raw.source}: no marker set given and the labels do not include "
                f"{', '.join(missing or lack)}; the file has {len(raw.labels)} labels: "
                f"{_short_list(raw.labels)}. Pass --markerset with a built-in "
                f"({', '.join(BUILTIN_MARKERSETS)}) or a YAML file mapping shoulder/elbow/wrist to these labels"
            )
    elif missing:
        raise MarkerFileError(
            f"{raw.source}: marker set {markerset.name} asks for labels not in the file: "
            f"{'; '.join(missing)}. The file has {len(raw.labels)} labels: {_short_list(raw.labels)}. "
            f"Use another --markerset (built-ins: {', '.join(BUILTIN_MARKERSETS)}) or edit the set"
        )
    for ours, v in markers.items():
        if not np.isfinite(v).any():
            log.warning(
                "%s: marker %s (%s) is missing in every frame",
                raw.source,
                ours,
                ", ".join(used[ours]),
            )
    return MarkerData(
        markers=markers,
        frame_numbers=raw.frame_numbers,
        rate_hz=raw.rate_hz,
        source=raw.source,
        labels=used,
        units="mm",
        source_units=raw.source_units,
    )
