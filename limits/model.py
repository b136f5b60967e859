"""``JointLimitModel``: a fitted joint-limit field and the questions it answers.

Inputs are orientations of the joint's child segment in its reference frame (for the shoulder:
the humerus frame of :mod:`limits.frames` in the ISB thorax or lab frame), as unit quaternions
``(..., 4)`` in (w, x, y, z) order or rotation matrices ``(..., 3, 3)``. Any leading batch
shape, float32 or float64, on any device: outputs follow the input's dtype and device. ``q`` and
``−q`` always get the same answer.

* ``field(q)``        the paper's field value ``f`` (``>= iso = 1`` inside), ``(...)``
* ``level(q)``        ``g = log f − log iso``: smooth everywhere, ``>= 0`` inside, ``(...)``
* ``contains(q)``     ``f >= iso``, bool ``(...)``
* ``distance_deg(q)`` signed angle (degrees) to the boundary: ``> 0`` inside, ``< 0`` outside
* ``penalty(q)``      0 inside, ``(angle outside in radians)²`` approximately outside; smooth
  (C¹) and autograd-friendly, for optimisers
* ``project(q)``      the closest valid orientation along the field's gradient (§5.1), landing a
  small margin inside; orientations already inside are returned unchanged

Model files are JSON (:meth:`save` / :meth:`load`) with a schema version, the chart, the
primitives, side, frame convention, units and provenance.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import platform
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import torch
from pydantic.dataclasses import dataclass

from ._checks import as_float_tensor, check_rotation_matrix, check_unit_quaternion
from .chart import Chart
from .config import STRICT, config_to_dict, load_config
from .field import BlobField, _activations
from .fileio import atomic_write
from .fit import GuidedFitConfig, PaperFitConfig, fit_guided, fit_paper
from .frames import frames_from_markers
from .lookup import LookupGrid
from .rotations import geodesic_angle, quaternion_mean

__all__ = ["SCHEMA_VERSION", "JointLimitModel", "LimitsConfig", "ModelFileError"]

SCHEMA_VERSION = 1
_MAX_SPREAD_DEG = 178.0  # samples farther than this from the chart's centre are refused
_LOOKUP_MIN_BATCH = 50_000  # contains() builds its lookup grid at the first batch this large
FORMAT = "armtrack.limits/joint-limit-model"
FRAME_CONVENTION = (
    "quaternion (w, x, y, z), real part first; rotation of the shoulder frame (columns: a1 upper arm "
    "shoulder->elbow, a2 = normal of the shoulder-elbow-wrist plane (elbow hinge axis), a3 = a1 x a2) "
    "in the reference frame; ISB thorax: X forward, Y up, Z right; left arms mirrored to the right"
)


class ModelFileError(ValueError):
    """A model file that cannot be used (corrupt, truncated, unknown version, wrong side)."""


@dataclass(config=STRICT)
class LimitsConfig:
    """Everything that decides a fit; saved into the model file's provenance."""

    method: Literal["guided", "paper"] = "guided"
    """``paper``: the seed paper's boundary-point fit; ``guided``: also uses every sample."""
    chart: Literal["rotvec", "vector"] = "rotvec"
    """3-D chart of the field: rotation vector (log map) or the quaternion's vector part."""
    stickiness: float = 5.0
    """k in f_i = exp(k (1 − |x − c_i|² / e_i²))."""
    iso: float = 1.0
    """Iso value of the boundary: valid where f >= iso."""
    seed: int = 0
    """Seed of every random choice in the fit."""
    min_elbow_flexion_deg: float = 20.0
    """Frames whose elbow flexion is below this are dropped (twist undefined near a straight arm)."""
    reference: Literal["auto", "isb", "lab"] = "auto"
    """Reference frame: ISB thorax when IJ/PX/C7/T8 are present (auto), or the lab axes."""
    project_margin_deg: float = 3.0
    """``project`` lands about this far inside the boundary (the boundary itself is uncertain)."""
    paper: PaperFitConfig = dataclasses.field(default_factory=PaperFitConfig)
    """Settings of the paper's method."""
    guided: GuidedFitConfig = dataclasses.field(default_factory=GuidedFitConfig)
    """Settings of the guided method."""


def _tensor_list(t: torch.Tensor) -> list[Any]:
    return t.detach().cpu().to(torch.float64).tolist()


class JointLimitModel:
    """A fitted joint-limit field (see the module docstring for the queries).

    Build one with :meth:`fit` (quaternions), :meth:`fit_markers` (marker arrays) or
    :meth:`load` (a model file).

    Example:
        >>> import torch
        >>> from limits import random_quaternion, axis_angle_to_quaternion
        >>> g = torch.Generator().manual_seed(0)
        >>> rv = (torch.rand(3000, 3, generator=g, dtype=torch.float64) - 0.5) * 1.6
        >>> quick = {"guided": {"steps": 60, "refine_rounds": 0}}
        >>> m = JointLimitModel.fit(axis_angle_to_quaternion(rv), quick)
        >>> m.contains(torch.tensor([1.0, 0.0, 0.0, 0.0])).item()
        True
        >>> m.contains(axis_angle_to_quaternion(torch.tensor([0.0, 2.5, 0.0]))).item()
        False
    """

    def __init__(
        self,
        field: BlobField,
        chart: Chart,
        *,
        side: str = "right",
        reference: str = "isb",
        method: str = "guided",
        boundary_scale: float = 1.0,
        project_margin_deg: float = 2.0,
        joint: str = "shoulder",
        fit_report: Mapping[str, Any] | None = None,
        provenance: Mapping[str, Any] | None = None,
    ) -> None:
        self.blobs = field.to(torch.float64)
        self.chart = Chart(chart.kind, chart.centre.to(torch.float64))
        self.side = side
        self.reference = reference
        self.method = method
        self.boundary_scale = float(boundary_scale)
        self.project_margin_deg = float(project_margin_deg)
        self.joint = joint
        self.fit_report = dict(fit_report or {})
        self.provenance = dict(provenance or {})
        self._lookup: dict[tuple[torch.dtype, str], LookupGrid] = {}
        # the field and the chart in each dtype / device queried so far (built once, then reused)
        self._fields: dict[tuple[torch.dtype, str], BlobField] = {}
        self._charts: dict[tuple[torch.dtype, str], Chart] = {}
        self._left_t: dict[tuple[torch.dtype, str], torch.Tensor] = {}

    # ------------------------------------------------------------------------------------ fitting

    @classmethod
    def fit(
        cls,
        quaternions: object,
        config: LimitsConfig | Mapping[str, Any] | None = None,
        *,
        side: str = "right",
        reference: str = "isb",
        provenance: Mapping[str, Any] | None = None,
        extra_report: Mapping[str, Any] | None = None,
    ) -> JointLimitModel:
        """Fit a model to orientations ``(n, 4)`` (w, x, y, z) of range-of-motion trials.

        Raises:
            ValueError: fewer than 50 orientations, or a cloud too spread for one chart.
        """
        cfg = config if isinstance(config, LimitsConfig) else load_config(LimitsConfig, config)
        t0 = time.perf_counter()
        q = check_unit_quaternion(quaternions, "quaternions").to(torch.float64).reshape(-1, 4)
        q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
        if q.shape[0] < 50:
            raise ValueError(
                f"quaternions: expected at least 50 orientations to fit a joint limit, got {q.shape[0]}; "
                f"record longer range-of-motion trials"
            )
        centre = quaternion_mean(q)
        chart = Chart(cfg.chart, centre)
        rel_angle = torch.rad2deg(geodesic_angle(centre, q))
        if float(rel_angle.max()) > _MAX_SPREAD_DEG:
            raise ValueError(
                f"quaternions: the orientations spread up to {float(rel_angle.max()):.0f}° from their mean "
                f"rotation; a single chart needs all within {_MAX_SPREAD_DEG:.0f}° (a relative rotation of "
                f"180° tears the chart); check for a flipped frame or a wrong side"
            )
        x = chart.to_chart(q)
        if cfg.method == "paper":
            blobs, report = fit_paper(
                x, cfg.paper, k=cfg.stickiness, iso=cfg.iso, unit=chart.radius
            )
        else:
            blobs, report = fit_guided(x, cfg.guided, k=cfg.stickiness, iso=cfg.iso, seed=cfg.seed)
        scale = _boundary_scale(blobs, chart, x)
        report = {
            **report,
            "samples": int(q.shape[0]),
            "max_angle_from_mean_deg": float(rel_angle.max()),
            "fit_seconds": time.perf_counter() - t0,
            **dict(extra_report or {}),
        }
        prov = {
            "config": config_to_dict(cfg),
            "armtrack_version": _version(),
            "torch": torch.__version__,
            "python": platform.python_version(),
            "created_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            **dict(provenance or {}),
        }
        return cls(
            blobs,
            chart,
            side=side,
            reference=reference,
            method=cfg.method,
            boundary_scale=scale,
            project_margin_deg=cfg.project_margin_deg,
            fit_report=report,
            provenance=prov,
        )

    @classmethod
    def fit_markers(
        cls,
        markers: Mapping[str, object],
        config: LimitsConfig | Mapping[str, Any] | None = None,
        *,
        side: Literal["right", "left"] = "right",
        provenance: Mapping[str, Any] | None = None,
    ) -> JointLimitModel:
        """Shoulder frames from markers (:func:`limits.frames_from_markers`), then :meth:`fit`.

        Dropped frames (missing markers, straight elbow) are counted in ``fit_report["frames"]``.
        """
        cfg = config if isinstance(config, LimitsConfig) else load_config(LimitsConfig, config)
        frames = frames_from_markers(
            markers,
            side=side,
            reference=cfg.reference,
            min_elbow_flexion_deg=cfg.min_elbow_flexion_deg,
        )
        if frames.quaternions.shape[0] == 0:
            raise ValueError(f"no usable frames: {frames.report()['dropped_by_reason']}")
        return cls.fit(
            frames.quaternions,
            cfg,
            side=side,
            reference=frames.reference,
            provenance=provenance,
            extra_report={"frames": frames.report()},
        )

    # ------------------------------------------------------------------------------------ queries

    def _chart_points(self, q: object, check: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """Validate ``q`` ((..., 4) quaternions or (..., 3, 3) matrices) → (quaternions, chart points).

        With ``check=False`` ``q`` must already be a float32/float64 tensor of unit quaternions
        ``(..., 4)``: nothing is validated (no host–device synchronisation).
        """
        if check:
            t = as_float_tensor(q, "q")
            if t.ndim >= 2 and tuple(t.shape[-2:]) == (3, 3):
                from .rotations import matrix_to_quaternion

                t = matrix_to_quaternion(check_rotation_matrix(t, "q"))
            else:
                t = check_unit_quaternion(t, "q")
            return t, self._chart_like(t).to_chart(t)
        return q, self._fast_chart(q)  # type: ignore[return-value]

    def _fast_chart(self, q: torch.Tensor) -> torch.Tensor:
        """:meth:`Chart.to_chart` with the centre's 4×4 product matrix cached (fewer small ops).

        The same maps (a test pins them equal): ``r = q_c⁻¹ ⊗ q`` on the ``w >= 0`` side, then
        ``x = v`` (vector chart) or ``x = v · 2 atan2(|v|, w) / |v|`` (rotation vector; a tiny
        floor under ``|v|`` keeps value and gradient finite at the centre, where the ratio is
        ``2 / w`` to rounding).
        """
        key = self._key(q)
        lt = self._left_t.get(key)
        if lt is None:
            c = self._chart_like(q)
            lt = self._left_t[key] = c._left_matrix(q).T.contiguous()
        r = q @ lt
        w = r[..., :1]
        r = torch.where(w < 0, -r, r)
        v = r[..., 1:]
        if self.chart.kind == "vector":
            return v
        n = torch.sqrt((v * v).sum(-1, keepdim=True) + 1e-30)
        return v * (2.0 * torch.atan2(n, r[..., :1]) / n)

    def _key(self, like: torch.Tensor) -> tuple[torch.dtype, str]:
        return (like.dtype, str(like.device))

    def _chart_like(self, like: torch.Tensor) -> Chart:
        key = self._key(like)
        c = self._charts.get(key)
        if c is None:
            c = self._charts[key] = Chart(
                self.chart.kind, self.chart.centre.to(dtype=like.dtype, device=like.device)
            )
        return c

    def _blobs(self, like: torch.Tensor) -> BlobField:
        key = self._key(like)
        f = self._fields.get(key)
        if f is None:
            f = self._fields[key] = self.blobs.to(like.dtype, like.device)
        return f

    def level(self, q: object, *, check: bool = True) -> torch.Tensor:
        """Level ``g = log f − log iso`` ``(...)``: ``>= 0`` inside, smooth everywhere.

        Args:
            q: unit quaternions ``(..., 4)`` (w, x, y, z) or rotation matrices ``(..., 3, 3)``.
            check: validate ``q`` (see :meth:`penalty` for ``check=False``).
        """
        _, x = self._chart_points(q, check)
        return self._blobs(x).level(x)

    def field(self, q: object) -> torch.Tensor:
        """The paper's field value ``f = Σ_i f_i`` ``(...)``; valid where ``f >= iso``."""
        return torch.exp(self.level(q)) * self.blobs.iso

    def contains(self, q: object) -> torch.Tensor:
        """Whether each orientation is humanly possible (``f >= iso``): bool ``(...)``."""
        _, x = self._chart_points(q)
        x = x.detach()
        key = (x.dtype, str(x.device))
        if key not in self._lookup:
            if x[..., 0].numel() < _LOOKUP_MIN_BATCH:
                # Small batches: exact evaluation is cheaper than building the lookup grid.
                return self._blobs(x).level(x) >= 0
            self._lookup[key] = LookupGrid.build(self._blobs(x), self.chart.radius)
        return self._lookup[key].contains(x)

    def penalty(self, q: object, *, check: bool = True) -> torch.Tensor:
        """0 inside; approximately ``(angle outside the boundary in radians)²`` outside.

        ``relu(−g / s)²`` with ``s`` the field's typical gradient at the boundary (per radian), so
        it is C¹, its gradient points back into the valid set, and it never vanishes far away.
        Differentiable in ``q`` by reverse-mode and forward-mode autograd.

        Args:
            q: unit quaternions ``(..., 4)`` (w, x, y, z) or rotation matrices ``(..., 3, 3)``.
            check: ``True`` (default) validates ``q`` (dtype, shape, finite, unit norm), which
                synchronises with the device. ``False`` is the fast path for optimisers' inner
                loops: ``q`` must be a float32/float64 tensor of unit quaternions ``(..., 4)``
                (matrices are not accepted) and nothing is checked — the same answers as
                ``check=True`` on valid input, garbage on invalid input.

        Returns:
            ``(...)`` in the input's dtype and device.
        """
        return self.penalty_residual(q, check=check) ** 2

    def penalty_residual(
        self, q: object, *, check: bool = True, signed: bool = False
    ) -> torch.Tensor:
        """``relu(−g / s)`` ``(...)``: the square root of :meth:`penalty`.

        The residual a least-squares solver (Gauss–Newton, Levenberg–Marquardt) needs for the
        penalty term; ``check`` as for :meth:`penalty`. With ``signed=True`` the ``relu`` is left
        out: ``−g / s``, negative inside (about minus the angle to the boundary in radians), whose
        derivative tells a solver where the penalty starts even from inside the valid set.
        """
        _, x = self._chart_points(q, check)
        u = self._blobs(x).level(x) / -self.boundary_scale
        return u if signed else torch.relu(u)

    def distance_deg(self, q: object, *, iterations: int = 12) -> torch.Tensor:
        """Signed angle in degrees from each orientation to the model's boundary ``(...)``.

        Positive inside, negative outside. The boundary point is found by Newton steps on the
        level along its gradient in the chart, and the angle measured on SO(3) (geodesic).
        """
        qq, x = self._chart_points(q)
        x = x.detach()
        blobs = self._blobs(x)
        g0 = blobs.level(x)
        xb = _newton_to_level(blobs, x, torch.zeros_like(g0), iterations, self.chart.radius)
        c = Chart(self.chart.kind, self.chart.centre.to(x))
        ang = torch.rad2deg(geodesic_angle(qq.detach(), c.from_chart(xb)))
        return torch.where(g0 >= 0, ang, -ang)

    def project(
        self, q: object, *, margin_deg: float | None = None, iterations: int = 12
    ) -> torch.Tensor:
        """The closest valid orientation (w, x, y, z) ``(..., 4)``; valid inputs come back unchanged.

        Newton steps along the field's gradient in the chart move each invalid orientation to the
        level that lies ``margin_deg`` (default: the model's ``project_margin_deg``) inside the
        boundary; any that still miss are bisected towards the strongest primitive's centre,
        which is always inside, so every result satisfies :meth:`contains`. The result is on the
        input's hemisphere (``dot(q_out, q_in) >= 0``).
        """
        qq, x = self._chart_points(q)
        qq, x = qq.detach(), x.detach()
        flat_q, flat_x = qq.reshape(-1, 4), x.reshape(-1, 3)
        blobs = self._blobs(flat_x)
        g = blobs.level(flat_x)
        out = flat_q.clone()
        bad = torch.nonzero(g < 0).flatten()
        if bad.numel():
            m = self.project_margin_deg if margin_deg is None else float(margin_deg)
            target = torch.full_like(g[bad], math.radians(m) * self.boundary_scale)
            xb = _newton_to_level(blobs, flat_x[bad], target, iterations, self.chart.radius)
            xb = _bisect_inside(blobs, flat_x[bad], xb, target)
            c = Chart(self.chart.kind, self.chart.centre.to(flat_x))
            qb = c.from_chart(xb)
            sign = torch.where((qb * flat_q[bad]).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(qb)
            out[bad] = qb * sign
        return out.reshape(qq.shape)

    # ------------------------------------------------------------------------------------- files

    def to_dict(self) -> dict[str, Any]:
        """The model as JSON-friendly data (schema version :data:`SCHEMA_VERSION`)."""
        return {
            "format": FORMAT,
            "schema_version": SCHEMA_VERSION,
            "joint": self.joint,
            "side": self.side,
            "reference": self.reference,
            "frame_convention": FRAME_CONVENTION,
            "units": {
                "chart": "radians (rotvec) or sin(angle/2) (vector)",
                "distance": "degrees",
                "penalty": "radians squared",
            },
            "method": self.method,
            "chart": self.chart.to_dict(),
            "field": {
                "kind": "blobby spherical primitives",
                "function": "f_i(x) = exp(k * (1 - |x - c_i|^2 / e_i^2)); f = sum_i f_i; valid where f >= iso",
                "stickiness": self.blobs.stickiness,
                "iso": self.blobs.iso,
                "centres": _tensor_list(self.blobs.centres),
                "radii": _tensor_list(self.blobs.radii),
            },
            "boundary_scale_per_rad": self.boundary_scale,
            "project_margin_deg": self.project_margin_deg,
            "fit_report": self.fit_report,
            "provenance": self.provenance,
        }

    def save(self, path: str | Path) -> None:
        """Write the model as JSON, atomically (a temporary file renamed into place)."""
        with atomic_write(path) as f:
            json.dump(self.to_dict(), f, indent=1, default=_json_default)
            f.write("\n")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "model") -> JointLimitModel:
        """Rebuild a model from :meth:`to_dict` data; every problem is a :class:`ModelFileError`."""
        if not isinstance(d, Mapping) or d.get("format") != FORMAT:
            raise ModelFileError(
                f"{source}: not an armtrack joint-limit model (missing format {FORMAT!r})"
            )
        ver = d.get("schema_version")
        if ver != SCHEMA_VERSION:
            raise ModelFileError(
                f"{source}: model schema version {ver!r} is not supported (this armtrack reads version "
                f"{SCHEMA_VERSION}); refit the model with `armtrack limits fit` or upgrade armtrack"
            )
        try:
            fd, cd = d["field"], d["chart"]
            centres = torch.tensor(fd["centres"], dtype=torch.float64)
            radii = torch.tensor(fd["radii"], dtype=torch.float64)
            centre = torch.tensor(cd["centre_wxyz"], dtype=torch.float64)
            blobs = BlobField(
                centres.reshape(-1, 3) if centres.numel() else centres,
                radii,
                float(fd["stickiness"]),
                float(fd["iso"]),
            )
            if centre.shape != (4,) or abs(float(centre.norm()) - 1) > 1e-6:
                raise ValueError("chart centre must be a unit quaternion (w, x, y, z)")
            chart = Chart(cd["kind"], centre)
            side = d["side"]
            if side not in ("right", "left"):
                raise ValueError(f"side must be 'right' or 'left', got {side!r}")
            return cls(
                blobs,
                chart,
                side=side,
                reference=str(d["reference"]),
                method=str(d.get("method", "unknown")),
                boundary_scale=float(d["boundary_scale_per_rad"]),
                project_margin_deg=float(d.get("project_margin_deg", 2.0)),
                joint=str(d.get("joint", "shoulder")),
                fit_report=d.get("fit_report", {}),
                provenance=d.get("provenance", {}),
            )
        except (KeyError, TypeError, ValueError, RuntimeError) as err:
            what = f"missing key {err}" if isinstance(err, KeyError) else str(err)
            raise ModelFileError(
                f"{source}: corrupt model file ({what}); refit it with `armtrack limits fit`"
            ) from None

    @classmethod
    def load(cls, path: str | Path, *, side: str | None = None) -> JointLimitModel:
        """Read a model file; ``side`` (if given) must match the model's.

        Raises:
            ModelFileError: missing, truncated or corrupt file, unknown version, or another side.
        """
        p = Path(path)
        if not p.is_file():
            raise ModelFileError(f"{p}: model file not found; fit one with `armtrack limits fit`")
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ModelFileError(
                f"{p}: not valid JSON ({err}); the file is truncated or corrupt — refit it"
            ) from None
        model = cls.from_dict(d, str(p))
        if side is not None and model.side != side:
            raise ModelFileError(
                f"{p}: this model is for the {model.side} side, but the {side} side was asked for; "
                f"fit a {side} model (armtrack limits fit --side {side})"
            )
        return model

    def __repr__(self) -> str:
        return (
            f"JointLimitModel(joint={self.joint!r}, side={self.side!r}, method={self.method!r}, "
            f"chart={self.chart.kind!r}, primitives={self.blobs.n_primitives})"
        )


# ---------------------------------------------------------------------------------------- helpers


def _version() -> str:
    from . import __version__

    return __version__


def _json_default(o: object) -> object:
    if isinstance(o, torch.Tensor):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _newton_to_level(
    blobs: BlobField, x: torch.Tensor, target: torch.Tensor, iterations: int, chart_radius: float
) -> torch.Tensor:
    """Move chart points ``x (n, 3)`` along ``∇g`` until ``g(x) = target`` (damped Newton).

    Points stop as soon as they are within 1e-4 of their target level (far below the model's
    accuracy); only the others are evaluated again.
    """
    max_step = 0.25 * chart_radius
    y = x.reshape(-1, 3).clone()
    tgt = target.reshape(-1)
    active = torch.arange(y.shape[0], device=y.device)
    for _ in range(iterations):
        if active.numel() == 0:
            break
        ya = y[active]
        g, grad = blobs.level_and_grad(ya)
        err = tgt[active] - g
        moving = err.abs() >= 1e-4
        gn2 = (grad * grad).sum(-1).clamp_min(1e-12)
        step = (err / gn2).unsqueeze(-1) * grad
        sn = torch.linalg.vector_norm(step, dim=-1, keepdim=True)
        step = step * torch.clamp(max_step / sn.clamp_min(1e-30), max=1.0)
        y[active] = torch.where(moving.unsqueeze(-1), ya + step, ya)
        active = active[moving]
    return y.reshape(x.shape)


def _bisect_inside(
    blobs: BlobField, x: torch.Tensor, xb: torch.Tensor, target: torch.Tensor
) -> torch.Tensor:
    """Where Newton's result ``xb`` is not inside, bisect from ``x`` towards a primitive centre."""
    g = blobs.level(xb)
    miss = g < 0
    if not bool(miss.any()):
        return xb
    xs = x[miss]
    # The centre of the primitive with the largest activation at x (its own level is >= k > 0).
    c, e, k = blobs.centres.to(xs), blobs.radii.to(xs), blobs.stickiness
    a = _activations(xs, c, e, k)
    centre = c[a.argmax(-1)]
    lo = torch.zeros(xs.shape[0], 1, dtype=xs.dtype, device=xs.device)  # outside end
    hi = torch.ones_like(lo)  # inside end (the centre)
    t_target = target[miss]
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        gm = blobs.level(xs + mid * (centre - xs))
        ok = (gm >= t_target).unsqueeze(-1)
        hi = torch.where(ok, mid, hi)
        lo = torch.where(ok, lo, mid)
    out = xb.clone()
    out[miss] = xs + hi * (centre - xs)
    return out


def _boundary_scale(blobs: BlobField, chart: Chart, x: torch.Tensor) -> float:
    """Median ``|∇g|`` per radian of rotation at boundary points of the fitted surface."""
    g = blobs.level(x)
    # Samples nearest the surface, moved onto it.
    near = x[torch.argsort(g.abs())[: min(2000, x.shape[0])]]
    xb = _newton_to_level(
        blobs, near, torch.zeros(near.shape[0], dtype=near.dtype), 12, chart.radius
    )
    _, grad = blobs.level_and_grad(xb)
    per_rad = torch.linalg.vector_norm(grad, dim=-1) / chart.angle_scale(xb)
    return float(per_rad.median())
