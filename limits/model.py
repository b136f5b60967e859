"""``JointLimitModel``: a fitted joint-limit field and the questions it answers.

Inputs are orientations of the joint's child segment in its reference frame (for the shoulder:
the humerus frame of :mod:`armtrack.limits.frames` in the ISB thorax or lab frame), as unit
quaternions ``(..., 4)`` in (w, x, y, z) order or rotation matrices ``(..., 3, 3)``. Any leading
batch shape, float32 or float64, on any device: outputs follow the input's dtype and device.
``q`` and ``−q`` always get the same answer.

* ``field(q)``        the paper's field value ``f`` (``>= iso = 1`` inside), ``(...)``
* ``level(q)``        ``g = log f − log iso``: smooth everywhere, ``>= 0`` inside, ``(...)``
* ``contains(q)``     ``f >= iso``, bool ``(...)``
* ``distance_deg(q)`` signed angle (degrees) to the boundary: ``> 0`` inside, ``< 0`` outside
* ``penalty(q)``      0 inside, ``(angle outside in radians)²`` approximately outside; smooth
  (C¹) and autograd-friendly, for optimisers
* ``inside_radius_rad(q)`` a certified radius (radians) of a ball of valid orientations
* ``project(q)``      a valid orientation near ``q``; orientations already inside are returned
  unchanged (:mod:`armtrack.limits.clamp`)

The numeric kernels live beside the field (:mod:`armtrack.limits.field`,
:mod:`armtrack.limits.kernel`), projection in :mod:`armtrack.limits.clamp`, model files in
:mod:`armtrack.limits.model_file`. How the queries work: docs/limits_queries.md.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import platform
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import torch
from pydantic.dataclasses import dataclass

from armtrack.checks import as_float_tensor, check_rotation_matrix, check_unit_quaternion
from armtrack.config import STRICT, config_to_dict, load_config
from armtrack.limits.chart import Chart
from armtrack.limits.clamp import (
    ProjectMethod,
    boundary_scale,
    check_clamp_samples,
    check_project_args,
    newton_to_level,
    round_to,
)
from armtrack.limits.clamp import project as _project
from armtrack.limits.field import FAST_CHUNK, BlobField, needs_x_grad
from armtrack.limits.field_fit import (
    GuidedFitConfig,
    PaperFitConfig,
    ProgressCallback,
    fit_guided,
    fit_paper,
)
from armtrack.limits.frames import frames_from_markers
from armtrack.limits.kernel import DeviceTensors, TensorCache, fused_level
from armtrack.limits.lookup import LookupGrid
from armtrack.limits.model_file import (
    CLAMP_DECIMALS,
    SCHEMA_VERSION,
    ModelFileError,
    model_arguments,
    model_to_dict,
    read_model_json,
    write_model,
)
from armtrack.limits.rotations import geodesic_angle, matrix_to_quaternion, quaternion_mean

__all__ = ["SCHEMA_VERSION", "JointLimitModel", "LimitsConfig", "ModelFileError"]

_MAX_SPREAD_DEG = 178.0  # samples farther than this from the chart's centre are refused
_LOOKUP_MIN_BATCH = 50_000  # contains() builds its lookup grid at the first batch this large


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
    min_knee_flexion_deg: float = 10.0
    """Hip models: frames whose knee flexion is below this are dropped (the same reason)."""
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
        self.clamp_samples = (
            None
            if clamp_samples is None
            else check_clamp_samples(torch.as_tensor(clamp_samples, dtype=torch.float64))
        )
        self.chart = Chart(chart.kind, chart.centre.to(torch.float64))
        self.side = side
        self.reference = reference
        self.method = method
        self.boundary_scale = float(boundary_scale)
        self.project_margin_deg = float(project_margin_deg)
        self.joint = joint
        self.fit_report = dict(fit_report or {})
        self.provenance = dict(provenance or {})
        # the field, chart, kernel tables, lookup grid and clamp samples per dtype and device
        self._tensors = TensorCache(self.blobs, self.chart, self.clamp_samples)

    # ------------------------------------------------------------------------------------ fitting

    @classmethod
    def fit(
        cls,
        quaternions: object,
        config: LimitsConfig | Mapping[str, Any] | None = None,
        *,
        side: str = "right",
        reference: str = "isb",
        joint: str = "shoulder",
        provenance: Mapping[str, Any] | None = None,
        extra_report: Mapping[str, Any] | None = None,
        progress: ProgressCallback | None = None,
    ) -> JointLimitModel:
        """Fit a model to orientations ``(n, 4)`` (w, x, y, z) of range-of-motion trials.

        ``progress`` is called once per round of the fit with a
        :class:`~armtrack.limits.field_fit.FitProgress` (it never changes the result).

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
                x, cfg.paper, k=cfg.stickiness, iso=cfg.iso, unit=chart.radius, progress=progress
            )
        else:
            blobs, report = fit_guided(
                x, cfg.guided, k=cfg.stickiness, iso=cfg.iso, seed=cfg.seed, progress=progress
            )
        scale = boundary_scale(blobs, chart, x)
        clamp_samples = None
        if cfg.clamp_shell_deg >= 0:
            depth_deg = torch.rad2deg(blobs.level(x) / scale)  # > 0 inside, approximately
            clamp_samples = round_to(x[depth_deg <= cfg.clamp_shell_deg], CLAMP_DECIMALS)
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
            joint=joint,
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
        joint: str = "shoulder",
    ) -> JointLimitModel:
        """The joint's frames from markers, then :meth:`fit`: the shoulder's
        (:func:`armtrack.limits.frames_from_markers`) or the hip's
        (:func:`armtrack.limits.joints.hip_frames_from_markers`, ``joint="hip"``).

        Dropped frames (missing markers, straight elbow or knee) are counted in
        ``fit_report["frames"]``.
        """
        cfg = config if isinstance(config, LimitsConfig) else load_config(LimitsConfig, config)
        if joint == "shoulder":
            frames = frames_from_markers(
                markers,
                side=side,
                reference=cfg.reference,
                min_elbow_flexion_deg=cfg.min_elbow_flexion_deg,
            )
        else:
            from armtrack.limits.joints import joint_frames

            frames = joint_frames(
                joint,
                markers,
                side=side,
                reference=cfg.reference,
                min_flexion_deg=cfg.min_knee_flexion_deg,
            )
        if frames.quaternions.shape[0] == 0:
            raise ValueError(f"no usable frames: {frames.report()['dropped_by_reason']}")
        return cls.fit(
            frames.quaternions,
            cfg,
            side=side,
            reference=frames.reference,
            joint=joint,
            provenance=provenance,
            extra_report={"frames": frames.report()},
        )

    # ------------------------------------------------------------------------------------ queries

    def _on(self, like: torch.Tensor) -> DeviceTensors:
        """The model's tensors in ``like``'s dtype and device."""
        return self._tensors(like)

    def _chart_like(self, like: torch.Tensor) -> Chart:
        """The chart in ``like``'s dtype and device."""
        return self._tensors(like).chart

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
            return matrix_to_quaternion(check_rotation_matrix(t, "q"))
        return check_unit_quaternion(t, "q")

    def _level_values(
        self, q: torch.Tensor, radius: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The level ``(...)`` of unit quaternions ``q (..., 4)``, unchecked, and with ``radius``
        the certified inside radius ``(...)``.

        Values only (no autograd) of up to ``FAST_CHUNK`` rows, and values with the radius at any
        size, take the fused kernel (:func:`armtrack.limits.kernel.fused_level`: an optimiser's
        inner loop, bound by the number of small ops); larger batches, and anything that may be
        differentiated, take the general path.
        """
        flat = q.reshape(-1, 4)
        if not needs_x_grad(flat) and (radius or flat.shape[0] <= FAST_CHUNK):
            g, rad = fused_level(flat, self._on(flat).tables, radius)
            shape = q.shape[:-1]
            return g.reshape(shape), None if rad is None else rad.reshape(shape)
        on = self._on(q)
        x = on.chart.to_chart(q)
        rad = self.inside_radius_rad(q, check=False) if radius else None
        return on.field.level(x), rad

    def inside_radius_rad(self, q: object, *, check: bool = True) -> torch.Tensor:
        """A certified inside radius ``(...)``, radians: every orientation within this geodesic
        angle of ``q`` is inside the model (``f >= iso``); 0 where ``q`` lies outside or no
        primitive's own iso-sphere holds it.

        A lower bound (from one primitive at a time, so well inside a blend of several it can be
        much smaller than :meth:`distance_deg`), cheap: an optimiser may skip the penalty —
        exactly 0 — for any step that stays within it. ``check`` as for :meth:`penalty`. See
        docs/limits_queries.md ("The inside radius").
        """
        if check:
            q = self._checked_quaternions(q)
        flat = q.detach().reshape(-1, 4)  # type: ignore[union-attr]
        rad = fused_level(flat, self._on(flat).tables, True)[1]
        return rad.reshape(q.shape[:-1])  # type: ignore[union-attr]

    def level(self, q: object, *, check: bool = True) -> torch.Tensor:
        """Level ``g = log f − log iso`` ``(...)``: ``>= 0`` inside, smooth everywhere.

        Args:
            q: unit quaternions ``(..., 4)`` (w, x, y, z) or rotation matrices ``(..., 3, 3)``.
            check: validate ``q`` (see :meth:`penalty` for ``check=False``).
        """
        if not check:
            return self._level_values(q)[0]  # type: ignore[arg-type]
        _, x = self._chart_points(q, check)
        return self._on(x).field.level(x)

    def field(self, q: object, *, check: bool = True) -> torch.Tensor:
        """The paper's field value ``f = Σ_i f_i`` ``(...)``; valid where ``f >= iso``.
        ``check`` as for :meth:`penalty`."""
        return torch.exp(self.level(q, check=check)) * self.blobs.iso

    def contains(self, q: object) -> torch.Tensor:
        """Whether each orientation is humanly possible (``f >= iso``): bool ``(...)``.

        The first batch of at least 50,000 orientations builds a lookup grid (per dtype and
        device) that answers later calls with the same results (docs/limits_queries.md).
        """
        _, x = self._chart_points(q)
        x = x.detach()
        on = self._on(x)
        if on.lookup is None:
            if x[..., 0].numel() < _LOOKUP_MIN_BATCH:
                # Small batches: exact evaluation is cheaper than building the lookup grid.
                return on.field.level(x) >= 0
            on.lookup = LookupGrid.build(on.field, self.chart.radius)
        return on.lookup.contains(x)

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
        on = self._on(x)
        g0 = on.field.level(x)
        xb = newton_to_level(on.field, x, torch.zeros_like(g0), iterations, self.chart.radius)
        ang = torch.rad2deg(geodesic_angle(qq.detach(), on.chart.from_chart(xb)))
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
        so ``project(−q) == −project(q)``. Two methods (docs/limits_queries.md, "Projection"):

        * ``"samples"``: the normalised mean of the ``k`` stored training samples
          (:attr:`clamp_samples`) nearest to ``q`` in geodesic angle, each taken on ``q``'s
          hemisphere; where that mean is not inside the model, the ``"gradient"`` method at
          margin 0 moves it onto the boundary. A larger ``k`` lands deeper inside and moves
          farther.
        * ``"gradient"``: damped Newton steps along the field's gradient in the chart to the
          level that lies ``margin_deg`` (default: the model's ``project_margin_deg``) inside the
          boundary; any that still miss are bisected towards the strongest primitive's centre,
          which is always inside.

        Args:
            q: unit quaternions ``(..., 4)`` (w, x, y, z) or rotation matrices ``(..., 3, 3)``,
                float32 or float64, any device.
            method: ``"samples"``, ``"gradient"`` or ``None`` (default): ``"samples"`` where the
                model stores clamp samples and ``margin_deg`` is not given, else ``"gradient"``
                (model files without clamp samples, or a margin asked for).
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
        method = check_project_args(method, k, margin_deg, self.clamp_samples is not None)
        qq, x = self._chart_points(q)
        return _project(
            qq.detach(),
            x.detach(),
            self._tensors,
            method=method,
            k=k,
            margin_deg=self.project_margin_deg if margin_deg is None else float(margin_deg),
            fallback_margin_deg=self.project_margin_deg,
            scale=self.boundary_scale,
            iterations=iterations,
        )

    # ------------------------------------------------------------------------------------- files

    def to_dict(self) -> dict[str, Any]:
        """The model as JSON-friendly data (schema version :data:`SCHEMA_VERSION`; the format is
        described in :mod:`armtrack.limits.model_file`)."""
        return model_to_dict(self)

    def save(self, path: str | Path) -> None:
        """Write the model as JSON, atomically (a temporary file renamed into place)."""
        write_model(self.to_dict(), path)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "model") -> JointLimitModel:
        """Rebuild a model from :meth:`to_dict` data; every problem is a :class:`ModelFileError`."""
        args = model_arguments(d, source)
        try:
            return cls(args.pop("field"), args.pop("chart"), **args)
        except ModelFileError:
            raise
        except (TypeError, ValueError) as err:  # e.g. a provenance that is not a mapping
            raise ModelFileError(
                f"{source}: corrupt model file ({err}); refit it with `armtrack limits fit`"
            ) from None

    @classmethod
    def load(cls, path: str | Path, *, side: str | None = None) -> JointLimitModel:
        """Read a model file; ``side`` (if given) must match the model's.

        Raises:
            ModelFileError: missing, truncated or corrupt file, another format or schema version,
                or another side.
        """
        p = Path(path)
        model = cls.from_dict(read_model_json(p), str(p))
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


def _version() -> str:
    from armtrack.limits import __version__

    return __version__
