"""``JointLimitModel``: a fitted joint-limit field and the questions it answers.

Inputs are orientations of the joint's child segment in its reference frame (for the shoulder:
the humerus frame of :mod:`armtrack.limits.frames` in the ISB thorax or lab frame), as unit quaternions
``(..., 4)`` in (w, x, y, z) order or rotation matrices ``(..., 3, 3)``. Any leading batch
shape, float32 or float64, on any device: outputs follow the input's dtype and device. ``q`` and
``−q`` always get the same answer.

* ``field(q)``        the paper's field value ``f`` (``>= iso = 1`` inside), ``(...)``
* ``level(q)``        ``g = log f − log iso``: smooth everywhere, ``>= 0`` inside, ``(...)``
* ``contains(q)``     ``f >= iso``, bool ``(...)``
* ``distance_deg(q)`` signed angle (degrees) to the boundary: ``> 0`` inside, ``< 0`` outside
* ``penalty(q)``      0 inside, ``(angle outside in radians)²`` approximately outside; smooth
  (C¹) and autograd-friendly, for optimisers
* ``project(q)``      a valid orientation near ``q``; orientations already inside are returned
  unchanged. Two methods: ``"samples"`` (default where the model stores clamp samples) takes the
  mean of the ``k`` training samples nearest to ``q`` in the chart; ``"gradient"`` (older model
  files, or on request) moves along the field's gradient (§5.1) to a small margin inside

Model files are JSON (:meth:`save` / :meth:`load`) with a schema version, the chart, the
primitives, side, frame convention, units and provenance, and optionally (``"clamp_samples"``)
the chart coordinates of the training samples near the boundary that ``project``'s
``"samples"`` method needs: rows ``[x, y, z]`` in the model's chart (``rotvec``: rotation
vector of ``q_c⁻¹ ⊗ q`` in radians; ``vector``: its quaternion vector part), rounded to 1e-6.
Files without the key (written before it existed) load and project with ``"gradient"``.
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
from armtrack.limits.chart import Chart
from armtrack.limits.clamp import (
    bisect_inside,
    boundary_scale,
    check_clamp_samples,
    newton_to_level,
    read_clamp_samples,
    round_to,
)
from armtrack.limits.field import _EXP_FLOOR, _FAST_CHUNK, BlobField, _needs_x_grad
from armtrack.limits.field_fit import GuidedFitConfig, PaperFitConfig, fit_guided, fit_paper
from armtrack.limits.frames import frames_from_markers
from armtrack.limits.lookup import LookupGrid
from armtrack.limits.rotations import geodesic_angle, quaternion_mean
from pydantic.dataclasses import dataclass

from armtrack.checks import as_float_tensor, check_rotation_matrix, check_unit_quaternion
from armtrack.config import STRICT, config_to_dict, load_config
from armtrack.fileio import atomic_write

__all__ = ["SCHEMA_VERSION", "JointLimitModel", "LimitsConfig", "ModelFileError"]

SCHEMA_VERSION = 1
_MAX_SPREAD_DEG = 178.0  # samples farther than this from the chart's centre are refused
_LOOKUP_MIN_BATCH = 50_000  # contains() builds its lookup grid at the first batch this large
_CLAMP_DECIMALS = 6  # clamp samples are stored rounded to 1e-6 chart units (radians for rotvec)
_KNN_ROWS = 4096  # query rows per block of the device k-nearest-neighbour search
_POINTS_SLOT = "@@armtrack-clamp-sample-rows@@"  # placeholder that save() fills with rows
ProjectMethod = Literal["samples", "gradient"]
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
    """``project(method="gradient")`` lands about this far inside the boundary (the boundary
    itself is uncertain)."""
    clamp_shell_deg: float = 10.0
    """Training samples less than this far inside the fitted boundary (degrees; outside ones
    too) are stored in the model for ``project(method="samples")``; negative: store none."""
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

    Attributes:
        clamp_samples: chart points ``(m, 3)`` float64 of the training samples near the boundary
            (model chart: radians for ``rotvec``), used by ``project(method="samples")``; None
            for models loaded from files written before they existed.

    Example:
        >>> import torch
        >>> from armtrack.limits import random_quaternion, axis_angle_to_quaternion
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
        clamp_samples: torch.Tensor | None = None,
    ) -> None:
        self.blobs = field.to(torch.float64)
        # chart points (n, 3) float64 of training samples near the boundary, or None
        self.clamp_samples = (
            None
            if clamp_samples is None
            else check_clamp_samples(torch.as_tensor(clamp_samples, dtype=torch.float64))
        )
        self._clamp_quats: torch.Tensor | None = None  # clamp_samples as quaternions (m, 4)
        self._clamp_tree: Any = None  # scipy cKDTree over ±clamp quaternions, built at first use
        self._clamp_like: dict[tuple[torch.dtype, torch.device], torch.Tensor] = {}
        self.chart = Chart(chart.kind, chart.centre.to(torch.float64))
        self.side = side
        self.reference = reference
        self.method = method
        self.boundary_scale = float(boundary_scale)
        self.project_margin_deg = float(project_margin_deg)
        self.joint = joint
        self.fit_report = dict(fit_report or {})
        self.provenance = dict(provenance or {})
        self._lookup: dict[tuple[torch.dtype, torch.device], LookupGrid] = {}
        # the field and the chart in each dtype / device queried so far (built once, then reused)
        self._fields: dict[tuple[torch.dtype, torch.device], BlobField] = {}
        self._charts: dict[tuple[torch.dtype, torch.device], Chart] = {}
        self._qtables: dict[tuple[torch.dtype, torch.device], tuple[torch.Tensor, ...]] = {}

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

        The model also keeps, as :attr:`clamp_samples`, the chart points ``(m, 3)`` of the
        samples less than ``config.clamp_shell_deg`` (default 10°) inside its boundary or outside
        it, rounded to 1e-6 chart units (radians for ``rotvec``), for ``project``'s
        ``"samples"`` method.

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
        scale = boundary_scale(blobs, chart, x)
        clamp_samples = None
        if cfg.clamp_shell_deg >= 0:
            depth_deg = torch.rad2deg(blobs.level(x) / scale)  # > 0 inside, approximately
            clamp_samples = round_to(x[depth_deg <= cfg.clamp_shell_deg], _CLAMP_DECIMALS)
        report = {
            **report,
            "samples": int(q.shape[0]),
            "clamp_samples": 0 if clamp_samples is None else int(clamp_samples.shape[0]),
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
            clamp_samples=clamp_samples,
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
        """Shoulder frames from markers (:func:`armtrack.limits.frames_from_markers`), then :meth:`fit`.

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
        t = self._checked_quaternions(q) if check else q
        return t, self._chart_like(t).to_chart(t)  # type: ignore[arg-type]

    @staticmethod
    def _checked_quaternions(q: object) -> torch.Tensor:
        """Validated unit quaternions ``(..., 4)`` from quaternions or rotation matrices."""
        t = as_float_tensor(q, "q")
        if t.ndim >= 2 and tuple(t.shape[-2:]) == (3, 3):
            from armtrack.limits.rotations import matrix_to_quaternion

            return matrix_to_quaternion(check_rotation_matrix(t, "q"))
        return check_unit_quaternion(t, "q")

    def _level_values(
        self, q: torch.Tensor, radius: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The level ``(...)`` of unit quaternions ``q (..., 4)``, unchecked, and with ``radius``
        the certified inside radius ``(...)``.

        Values only (no autograd) of up to ``_FAST_CHUNK`` rows, and values with the radius at
        any size, take :meth:`_fused_rows` (chart map, field and radius in one pass: what an
        optimiser's inner loop, a handful of poses per call and so bound by the number of small
        ops, pays); larger batches, and anything that may be differentiated, take the general
        path.
        """
        flat = q.reshape(-1, 4)
        if not _needs_x_grad(flat) and (radius or flat.shape[0] <= _FAST_CHUNK):
            g, rad = self._fused_chunks(flat, radius)
            shape = q.shape[:-1]
            return g.reshape(shape), None if rad is None else rad.reshape(shape)
        x = self._chart_like(q).to_chart(q)
        rad = self.inside_radius_rad(q, check=False) if radius else None
        return self._blobs(x).level(x), rad

    def _fused_chunks(
        self, flat: torch.Tensor, radius: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """:meth:`_fused_rows` over ``flat (n, 4)`` in blocks of ``_FAST_CHUNK`` rows."""
        if 0 < flat.shape[0] <= _FAST_CHUNK:  # the optimisers' case: no concatenation
            return self._fused_rows(flat, radius)
        parts = [
            self._fused_rows(flat[s : s + _FAST_CHUNK], radius)
            for s in range(0, flat.shape[0], _FAST_CHUNK)
        ]
        if not parts:
            return flat.new_zeros(0), flat.new_zeros(0) if radius else None
        g = torch.cat([p[0] for p in parts])
        return g, torch.cat([p[1] for p in parts]) if radius else None  # type: ignore[misc]

    def _fused_rows(
        self, flat: torch.Tensor, radius: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Level ``(n,)`` and, with ``radius``, the certified inside radius ``(n,)`` (radians) of
        unit quaternions ``flat (n, 4)``, values only, in about 20 small ops.

        The activations ``a_i = W₄ + x·W₀₋₂ + |x|²·W₃`` of :func:`armtrack.limits.field._tables` only need
        ``v·(W₀₋₂)`` and ``|x|``: with ``r = q_c⁻¹ ⊗ q = (w, v)`` and ``t = atan(|v| / w)``
        (``±θ/2``, ``θ`` the angle of ``r``, signed like ``w``: the chart's ``w >= 0`` side), the
        rotation-vector chart is ``x = v · 2t / |v|`` with ``|x|² = 4t²``, the vector chart
        ``x = ±v``. One product with the cached ``[L | 2 L₁₋₃ W₀₋₂]`` gives ``r`` and the
        projections together. The same values as the general path to rounding (a test pins them).

        The radius (see :meth:`inside_radius_rad`): primitive ``i``'s own iso-sphere, of radius
        ``ê_i = e_i √(1 − log(iso) / k)``, lies inside the valid set (``f >= f_i >= iso`` there),
        so the chart ball of radius ``ρ = max_i (ê_i − |x − c_i|)`` around ``x`` does; a rotation
        by ``α`` moves the rotation vector by at most ``α · (θ'/2) / sin(θ'/2)`` while its angle
        stays below ``θ' = |x| + ρ < π`` (the norm of the log map's differential), and the
        quaternion's vector part by at most ``α / 2`` while ``w`` keeps its sign.
        """
        key = self._key(flat)
        tab = self._qtables.get(key)
        if tab is None:
            tab = self._qtables[key] = self._quaternion_tables(flat)
        m_all, w3, w4, e, c1 = tab
        rotvec = self.chart.kind == "rotvec"
        w, v, vw = (flat @ m_all).split((1, 3, w3.shape[-1]), -1)
        n = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
        if rotvec:  # the tables hold the factors 2 (of x·W) and 4 (of |x|²)
            t = torch.atan(n / w)
            s = t / n.clamp_min(torch.finfo(n.dtype).tiny)
        else:
            t, s = n, torch.copysign(torch.ones_like(w), w)
        a = torch.addmm(w4, t * t, w3).addcmul_(s, vw)  # (n, P)
        rad = None
        if radius:
            k = self.blobs.stickiness
            # ê_i − |x − c_i| = e_i (√c1 − √(c1 − a_i / k)),  c1 = 1 − log(iso) / k
            rho = (e * (math.sqrt(c1) - (a * (-1.0 / k)).add_(c1).clamp_min_(0.0).sqrt_())).amax(
                -1, keepdim=True
            )
            if rotvec:
                ax = 2.0 * t.abs()  # |x|, the angle of r
                rho = torch.minimum(rho, 0.99 * (math.pi - ax))
                rad = rho * torch.sinc((ax + rho) / (2.0 * math.pi))  # ρ · sin(θ'/2) / (θ'/2)
            else:
                rad = 2.0 * torch.minimum(rho, w.abs())
            rad = rad.clamp_min(0.0)[:, 0]
        m = a.amax(-1, keepdim=True)
        lse = m + torch.log(a.sub_(m).clamp_min_(_EXP_FLOOR).exp_().sum(-1, keepdim=True))
        return lse[:, 0], rad

    def _quaternion_tables(self, like: torch.Tensor) -> tuple[Any, ...]:
        """The cached tables of :meth:`_fused_rows`: ``[L | c L₁₋₃ W₀₋₂]`` ``(4, 4 + P)``,
        ``c² W₃`` ``(1, P)``, ``W₄ − log iso`` ``(P,)`` (``L``: the chart centre's left product;
        ``c = 2`` for ``rotvec``, 1 for ``vector``), the radii ``(P,)`` and ``1 − log(iso) / k``."""
        lt = self._chart_like(like).left_t(like)
        blobs = self._blobs(like)
        w, _ = blobs._tables_like(lt)
        c = 2.0 if self.chart.kind == "rotvec" else 1.0
        m_all = torch.cat((lt, c * (lt[:, 1:] @ w[:3])), -1).contiguous()
        log_iso = math.log(self.blobs.iso)
        return (
            m_all,
            (c * c) * w[3:4].contiguous(),
            w[4] - log_iso,
            blobs.radii,
            1.0 - log_iso / self.blobs.stickiness,
        )

    def inside_radius_rad(self, q: object, *, check: bool = True) -> torch.Tensor:
        """A certified inside radius ``(...)``, radians: every orientation within this geodesic
        angle of ``q`` is inside the model (``f >= iso``); 0 where ``q`` lies outside or no
        primitive's own iso-sphere holds it.

        A lower bound (from one primitive at a time, so well inside a blend of several it can be
        much smaller than :meth:`distance_deg`), exact up to rounding and cheap: an optimiser may
        skip the penalty — exactly 0 — for any step that stays within the radius. ``check`` as
        for :meth:`penalty`.
        """
        if check:
            q = self._checked_quaternions(q)
        rad = self._fused_chunks(q.detach().reshape(-1, 4), True)[1]  # type: ignore[union-attr]
        return rad.reshape(q.shape[:-1])  # type: ignore[union-attr,union-attr]

    def _key(self, like: torch.Tensor) -> tuple[torch.dtype, torch.device]:
        return (like.dtype, like.device)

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
        if not check:
            return self._level_values(q)[0]  # type: ignore[arg-type]
        _, x = self._chart_points(q, check)
        return self._blobs(x).level(x)

    def field(self, q: object, *, check: bool = True) -> torch.Tensor:
        """The paper's field value ``f = Σ_i f_i`` ``(...)``; valid where ``f >= iso``.
        ``check`` as for :meth:`penalty`."""
        return torch.exp(self.level(q, check=check)) * self.blobs.iso

    def contains(self, q: object) -> torch.Tensor:
        """Whether each orientation is humanly possible (``f >= iso``): bool ``(...)``."""
        _, x = self._chart_points(q)
        x = x.detach()
        key = self._key(x)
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
        self,
        q: object,
        *,
        check: bool = True,
        signed: bool = False,
        return_inside_radius: bool = False,
    ) -> Any:
        """``relu(−g / s)`` ``(...)``: the square root of :meth:`penalty`.

        The residual a least-squares solver (Gauss–Newton, Levenberg–Marquardt) needs for the
        penalty term; ``check`` as for :meth:`penalty`. With ``signed=True`` the ``relu`` is left
        out: ``−g / s``, negative inside (about minus the angle to the boundary in radians), whose
        derivative tells a solver where the penalty starts even from inside the valid set.

        With ``return_inside_radius=True`` returns ``(residual, radius)``, ``radius`` being
        :meth:`inside_radius_rad` (no autograd), computed in the same pass when ``check=False``:
        a solver may skip the penalty for steps that stay within it.
        """
        if return_inside_radius:
            t = self._checked_quaternions(q) if check else q
            g, rad = self._level_values(t, radius=True)  # type: ignore[arg-type]
        else:
            g, rad = self.level(q, check=check), None
        u = g / -self.boundary_scale
        u = u if signed else torch.relu(u)
        return u if rad is None else (u, rad)

    def distance_deg(self, q: object, *, iterations: int = 12) -> torch.Tensor:
        """Signed angle in degrees from each orientation to the model's boundary ``(...)``.

        Positive inside, negative outside. The boundary point is found by Newton steps on the
        level along its gradient in the chart, and the angle measured on SO(3) (geodesic).
        """
        qq, x = self._chart_points(q)
        x = x.detach()
        blobs = self._blobs(x)
        g0 = blobs.level(x)
        xb = newton_to_level(blobs, x, torch.zeros_like(g0), iterations, self.chart.radius)
        c = Chart(self.chart.kind, self.chart.centre.to(x))
        ang = torch.rad2deg(geodesic_angle(qq.detach(), c.from_chart(xb)))
        return torch.where(g0 >= 0, ang, -ang)

    def project(
        self,
        q: object,
        *,
        method: ProjectMethod | None = None,
        k: int = 10,
        margin_deg: float | None = None,
        iterations: int = 12,
    ) -> torch.Tensor:
        """A valid orientation (w, x, y, z) ``(..., 4)`` near each of ``q``; valid ones unchanged.

        Orientations the model accepts (``level >= 0``) come back bit for bit; every result
        satisfies :meth:`contains` and lies on the input's hemisphere (``dot(q_out, q_in) >= 0``),
        so ``project(−q) == −project(q)``. Two methods:

        * ``"samples"``: the normalised mean of the ``k`` stored training samples
          (:attr:`clamp_samples`) nearest to ``q`` in geodesic angle, each taken on ``q``'s
          hemisphere. Where that mean is not inside the model, the ``"gradient"`` method at
          margin 0 moves it onto the boundary. On the default synthetic subject, among the band
          poses the model rejects, 95.5% of the clamped poses are valid under the truth, moving
          1.237× the nearest valid angle (median); a larger ``k`` lands deeper inside and moves
          farther (on an earlier fit: k = 8: 93%, 1.235×; k = 12: 97%, 1.25×). Neighbours in the
          chart's Euclidean metric did worse (k = 8: 94%, 1.26×): the chart stretches angles
          unevenly. Nearest neighbours: a ``scipy`` k-d tree over ``±`` the samples built at the
          first call and kept (CPU), or ``|q·s|`` + ``topk`` on the input's device (CUDA).
        * ``"gradient"``: damped Newton steps along the field's gradient in the chart to the
          level that lies ``margin_deg`` (default: the model's ``project_margin_deg``) inside the
          boundary; any that still miss are bisected towards the strongest primitive's centre,
          which is always inside. About 67% valid under the truth on the earlier fit (the
          fitted boundary is off by a few degrees), 1.33× the nearest angle.

        Args:
            q: unit quaternions ``(..., 4)`` (w, x, y, z) or rotation matrices ``(..., 3, 3)``,
                float32 or float64, any device.
            method: ``"samples"``, ``"gradient"`` or ``None`` (default): ``"samples"`` where the
                model stores clamp samples (fitted by this version) and ``margin_deg`` is not
                given, else ``"gradient"`` (model files written before clamp samples existed, or
                a margin asked for).
            k: neighbours averaged by ``"samples"`` (at most the number stored); more is safer
                and moves farther.
            margin_deg: the ``"gradient"`` method's margin inside the boundary, degrees (default:
                ``project_margin_deg``); ``"samples"`` has none (its fallback targets the
                boundary itself).
            iterations: Newton steps of the gradient method.

        Returns:
            ``(..., 4)`` unit quaternions (w, x, y, z) in the input's dtype and device.

        Raises:
            ValueError: an unknown ``method``, ``k < 1``, ``margin_deg`` with ``"samples"``, or
                ``"samples"`` on a model without clamp samples (refit it with `armtrack limits
                fit`).
        """
        if method is None:
            use_samples = self.clamp_samples is not None and margin_deg is None
            method = "samples" if use_samples else "gradient"
        if method not in ("samples", "gradient"):
            raise ValueError(f"method: expected 'samples', 'gradient' or None, got {method!r}")
        if method == "samples":
            if self.clamp_samples is None:
                raise ValueError(
                    "method='samples': this model stores no clamp samples (a model file written "
                    "before they existed); refit it with `armtrack limits fit` or use "
                    "method='gradient'"
                )
            if margin_deg is not None:
                raise ValueError(
                    "margin_deg: only the 'gradient' method has a margin; pass method='gradient' "
                    "or leave margin_deg out"
                )
            if isinstance(k, bool) or not isinstance(k, int) or k < 1:
                raise ValueError(f"k: expected an integer >= 1, got {k!r}")
        qq, x = self._chart_points(q)
        qq, x = qq.detach(), x.detach()
        flat_q, flat_x = qq.reshape(-1, 4), x.reshape(-1, 3)
        blobs = self._blobs(flat_x)
        g = blobs.level(flat_x)
        out = flat_q.clone()
        bad = torch.nonzero(g < 0).flatten()
        if bad.numel():
            if method == "samples":
                qb = self._project_samples(flat_q[bad], flat_x[bad], k, iterations)
            else:
                m = self.project_margin_deg if margin_deg is None else float(margin_deg)
                qb = self._project_gradient(flat_x[bad], m, iterations)
            sign = torch.where((qb * flat_q[bad]).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(qb)
            out[bad] = qb * sign
        return out.reshape(qq.shape)

    def _project_gradient(
        self, x: torch.Tensor, margin_deg: float, iterations: int
    ) -> torch.Tensor:
        """Chart points ``(n, 3)`` outside → quaternions ``(n, 4)`` (canonical sign) inside."""
        blobs = self._blobs(x)
        target = torch.full_like(x[:, 0], math.radians(margin_deg) * self.boundary_scale)
        xb = newton_to_level(blobs, x, target, iterations, self.chart.radius)
        xb = bisect_inside(blobs, x, xb, target)
        return self._chart_like(x).from_chart(xb)

    def _project_samples(
        self, q: torch.Tensor, x: torch.Tensor, k: int, iterations: int
    ) -> torch.Tensor:
        """Quaternions ``q (n, 4)`` outside (chart points ``x (n, 3)``) → quaternions ``(n, 4)``
        inside: the mean of the ``k`` geodesically nearest clamp samples, else the gradient
        projection (margin 0) from that mean."""
        qy = self._neighbour_mean(q, k)
        chart, blobs = self._chart_like(x), self._blobs(x)
        # judged on the quaternion returned (chart round trip included), as contains() will
        xy = chart.to_chart(qy)
        miss = torch.nonzero(blobs.level(xy) < 0).flatten()
        if miss.numel():
            qy[miss] = self._project_gradient(xy[miss], 0.0, iterations)
            still = miss[blobs.level(chart.to_chart(qy[miss])) < 0]
            if still.numel():  # rounding at the boundary: the default margin from q itself
                qy[still] = self._project_gradient(x[still], self.project_margin_deg, iterations)
        return qy

    def _sample_quaternions(self) -> torch.Tensor:
        """The clamp samples as unit quaternions ``(m, 4)`` float64 (the chart's sign)."""
        if self._clamp_quats is None:
            assert self.clamp_samples is not None  # checked by project()
            self._clamp_quats = self.chart.from_chart(self.clamp_samples)
        return self._clamp_quats

    def _neighbour_mean(self, q: torch.Tensor, k: int) -> torch.Tensor:
        """Unit quaternions ``(n, 4)``: the normalised mean of the ``k`` clamp samples nearest to
        each of ``q (n, 4)`` in geodesic angle, each sample on ``q``'s hemisphere.

        Geodesic, not Euclidean in the chart: the chart stretches angles unevenly (a rotation
        vector's length is the angle, its direction is not), and chart neighbours sit farther
        from the truly nearest valid pose. For unit quaternions ``|q − s|² = 2 − 2 q·s``, so
        the nearest of ``±s`` in R⁴ is the one at the smallest angle.
        """
        samples = self._sample_quaternions()
        k = min(k, samples.shape[0])
        if q.device.type == "cpu":
            if self._clamp_tree is None:
                from scipy.spatial import cKDTree

                # sliding-midpoint splits and leaves of 32: the samples lie on a thin shell of
                # S³, and these queries run ~1.5× faster than with scipy's defaults (same answers)
                self._clamp_tree = cKDTree(
                    torch.cat([samples, -samples]).numpy(),
                    leafsize=32,
                    balanced_tree=False,
                    compact_nodes=False,
                )
            _, idx = self._clamp_tree.query(
                q.to(torch.float64).numpy(), k=k, workers=torch.get_num_threads()
            )
            idx = torch.as_tensor(idx, dtype=torch.long).reshape(q.shape[0], k)
            mean = torch.from_numpy(self._clamp_tree.data)[idx].sum(1)  # the tree's ±samples
        else:
            key = self._key(q)
            s = self._clamp_like.get(key)
            if s is None:
                s = self._clamp_like[key] = samples.to(dtype=q.dtype, device=q.device)
            sums = []
            for qb in q.split(_KNN_ROWS):
                dots = qb @ s.T
                idx = dots.abs().topk(k, dim=-1).indices
                nb = s[idx] * torch.sign(torch.gather(dots, 1, idx)).unsqueeze(-1)
                sums.append(nb.sum(1))
            mean = torch.cat(sums)
        mean = mean / torch.linalg.vector_norm(mean, dim=-1, keepdim=True)
        return mean.to(q.dtype)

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
            **(
                {}
                if self.clamp_samples is None
                else {
                    "clamp_samples": {
                        "description": "training samples near the boundary, for "
                        "project(method='samples'): chart coordinates [x, y, z] in the model's "
                        "chart (rotvec: rotation vector of q_c^-1 * q, radians; vector: its "
                        "quaternion vector part)",
                        "decimals": _CLAMP_DECIMALS,
                        "points": _tensor_list(self.clamp_samples),
                    }
                }
            ),
        }

    def save(self, path: str | Path) -> None:
        """Write the model as JSON, atomically (a temporary file renamed into place)."""
        d = self.to_dict()
        rows: list[Any] = []
        if "clamp_samples" in d:  # one [x, y, z] row per line (indented, it is 1.5× larger)
            rows = d["clamp_samples"]["points"]
            d["clamp_samples"] = {**d["clamp_samples"], "points": _POINTS_SLOT}
        with atomic_write(path) as f:
            text = json.dumps(d, indent=1, default=_json_default)
            if rows:
                body = ",\n   ".join(json.dumps(r) for r in rows)
                text = text.replace(json.dumps(_POINTS_SLOT), f"[\n   {body}\n  ]", 1)
            f.write(text)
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
                clamp_samples=read_clamp_samples(d.get("clamp_samples")),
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
    from armtrack.limits import __version__

    return __version__


def _json_default(o: object) -> object:
    if isinstance(o, torch.Tensor):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
