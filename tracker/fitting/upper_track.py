"""Tracking the upper body through a sequence of clouds, from data alone.

Per frame (:meth:`UpperBodyTracker.step`), on a cloud whose background is already removed
(:func:`armtrack.tracker.sensing.segment.remove_background`):

1. the cloud is thinned (a voxel grid of ``voxel_mm``, then at most ``max_points`` drawn with a
   seed of the frame);
2. the **start**: the last frame's parameters (warm), or a **whole-body search** on the first
   frame and after a lost one (:func:`search_upper_body`): the thorax from the cloud's shape (the
   top of the head, the chest's horizontal extent, facing the cameras), refined alone, then for
   each arm a grid of shoulder rotations and elbow flexions scored with the other arm held, the
   best few of each arm paired and refined together on the data alone, each arm moved to the
   exactly equivalent pose the priors like best
   (:func:`~armtrack.tracker.fitting.upper_fit.prefer_equivalents`: a half-turned shoulder
   with the elbow bent backwards is the same surface as the valid pose, and a prior-bound
   refinement could not cross from one to the other), and refined again with the priors;
3. near a straight elbow, where the upper arm's twist cannot be seen, extra starts turned about
   that upper arm by each of ``straight_twists_deg``: the lowest objective wins, but the warm
   start keeps the frame unless another beats it by more than ``tie_tolerance`` (relative);
4. :func:`armtrack.tracker.fitting.upper_fit.fit_upper_body` from every start at once; the
   winner's arms moved to their preferred equivalents and refined when that changes one;
5. the frame is judged by its data: the share of cloud points farther than ``lost_distance_mm``
   from the body's surface (``unexplained``). Above ``lost_fraction`` the frame is searched
   afresh; the better of the two is kept, with status ``reinit`` when the search explains the
   data, ``lost`` when neither does (a lost frame is searched again on the next one).

Statuses: ``ok``, ``reinit``, ``lost``, ``no_data`` (too few points: the last pose is carried,
NaN before any). ``use_limits=False`` in the fit turns off exactly the priors: the starts, the
search, the schedule and the judging are the same (without priors no equivalent is preferred:
the data cannot tell them apart). Nothing here reads ground truth.

Example:
    >>> cfg = UpperTrackConfig()
    >>> cfg.fit.use_limits, cfg.straight_twists_deg
    (True, (90.0, -90.0, 180.0))
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from pydantic import Field
from pydantic.dataclasses import dataclass as pydantic_dataclass

from armtrack.config import STRICT
from armtrack.limits.model import JointLimitModel
from armtrack.limits.rotations import (
    axis_angle_to_quaternion,
    matrix_to_quaternion,
    quaternion_multiply,
)
from armtrack.tracker.fitting.arm_fit import search_grid
from armtrack.tracker.fitting.upper_body import UpperBodySizes, as_size_tensor, size_index
from armtrack.tracker.fitting.upper_distance_kernel import nearest_part_distances
from armtrack.tracker.fitting.upper_fit import (
    UpperFitConfig,
    UpperFitResult,
    evaluate_upper_body,
    fit_upper_body,
    prefer_equivalents,
)
from armtrack.tracker.fitting.upper_kinematics import (
    JOINT_NAMES,
    UpperBodyParams,
    forward_upper_body,
)

__all__ = [
    "FRAME_STATUSES",
    "UpperBodyTracker",
    "UpperFramePose",
    "UpperTrackConfig",
    "prepare_points",
    "search_upper_body",
    "thorax_from_cloud",
    "track_upper_clouds",
]

log = logging.getLogger(__name__)

#: Per-frame statuses of :class:`UpperFramePose`.
FRAME_STATUSES = ("ok", "reinit", "lost", "no_data")

_THORAX_FREE = torch.tensor([True] * 6 + [False] * 10)


@pydantic_dataclass(config=STRICT)
class UpperTrackConfig:
    """How a sequence is tracked (lengths in mm, angles in degrees)."""

    fit: UpperFitConfig = dataclasses.field(default_factory=UpperFitConfig)
    """The per-frame fit (priors, kernel, optimiser)."""
    voxel_mm: float = Field(25.0, ge=0.0)
    """Voxel size of the thinning grid (0: no grid)."""
    max_points: int = Field(1200, ge=50)
    """At most this many points per frame after the grid (drawn with a seed of the frame)."""
    min_points: int = Field(150, ge=1)
    """Fewer points than this after background removal: the frame is ``no_data``."""
    seed: int = Field(0, ge=0)
    """Seeds the draw of points (with the frame number)."""
    warm_max_iter: int = Field(12, ge=1)
    """Iterations of a warm-started frame's fit."""
    straight_below_deg: float = Field(25.0, ge=0.0)
    """An arm whose last flexion is within this of straight gets the twisted starts."""
    straight_twists_deg: tuple[float, ...] = (90.0, -90.0, 180.0)
    """Turns about the upper arm of the extra starts near a straight elbow (empty: none)."""
    tie_tolerance: float = Field(1e-3, ge=0.0)
    """Another start replaces the warm one only if its objective is lower by this fraction."""
    facing: Literal["cameras", "both"] = "cameras"
    """The search's thorax faces the cameras' side of the chest (``cameras``: the subject faces
    the rig, within ±90°), or both facings are tried (``both``: twice the search time)."""
    search_elevations_deg: tuple[float, ...] = (15.0, 55.0, 95.0, 135.0)
    """Arm elevations of the search grid (0: hanging)."""
    search_planes_deg: tuple[float, ...] = (-45.0, 0.0, 45.0, 90.0, 135.0)
    """Planes of elevation of the grid (0 abduction, 90 flexion; limits.rotations)."""
    search_twists_deg: tuple[float, ...] = (-60.0, 0.0, 60.0)
    """Upper-arm twists of the grid."""
    search_flexions_deg: tuple[float, ...] = (10.0, 60.0, 110.0)
    """Elbow flexions of the grid."""
    search_keep: int = Field(3, ge=1)
    """Best grid poses kept per arm; their pairs (``keep²``) are refined together."""
    search_max_iter: int = Field(12, ge=1)
    """Iterations of each refinement of the search (thorax alone, then the pairs)."""
    lost_distance_mm: float = Field(40.0, gt=0.0)
    """A cloud point farther than this from the body's surface is unexplained."""
    lost_fraction: float = Field(0.2, gt=0.0, le=1.0)
    """A fit leaving more than this share of the points unexplained is searched afresh."""


@dataclass(frozen=True)
class UpperFramePose:
    """The tracker's answer for one frame (units in the names; sides right then left; shoulder
    quaternions (w, x, y, z) in the ISB thorax frame, right-arm convention, the left mirrored).

    ``objective`` and ``terms`` are the fit's (weighted, :data:`armtrack.tracker.fitting.upper_fit.TERM_NAMES`);
    ``unexplained`` is the share of the frame's points farther than ``lost_distance_mm`` from
    the surface; ``limit_field`` per arm is ``model.field(q)`` (``>= 1`` inside the learned
    range; NaN without a model).
    """

    frame: int
    status: str
    init: str
    thorax_rotvec_rad: tuple[float, float, float]
    thorax_translation_mm: tuple[float, float, float]
    shoulder_quaternion_wxyz: tuple[tuple[float, ...], tuple[float, ...]]
    elbow_flexion_deg: tuple[float, float]
    pronation_deg: tuple[float, float]
    joints_mm: tuple[tuple[float, float, float], ...]
    objective: float
    terms: dict[str, float]
    unexplained: float
    limit_field: tuple[float, float]
    n_points: int
    starts: int
    iterations: int
    fit_time_s: float

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (lists for tuples; joints by name)."""
        d = dataclasses.asdict(self)
        d["joints_mm"] = {n: list(p) for n, p in zip(JOINT_NAMES, self.joints_mm, strict=True)}
        return {k: _listify(v) for k, v in d.items()}

    @property
    def params(self) -> UpperBodyParams:
        """The frame's parameters, float64, batch ``()``."""
        t = torch.tensor
        return UpperBodyParams(
            t(self.thorax_rotvec_rad, dtype=torch.float64),
            t(self.thorax_translation_mm, dtype=torch.float64),
            t(self.shoulder_quaternion_wxyz, dtype=torch.float64),
            torch.deg2rad(t(self.elbow_flexion_deg, dtype=torch.float64)),
            torch.deg2rad(t(self.pronation_deg, dtype=torch.float64)),
        )


def _listify(v: Any) -> Any:
    if isinstance(v, tuple | list):
        return [_listify(x) for x in v]
    if isinstance(v, dict):
        return {k: _listify(x) for k, x in v.items()}
    return v


def prepare_points(points_mm: np.ndarray, cfg: UpperTrackConfig, frame: int) -> np.ndarray:
    """The points a frame is fitted to ``(M, 3)`` float64 from ``(N, 3)`` world mm: non-finite
    rows dropped, a voxel grid of ``cfg.voxel_mm`` (open3d, centroid per voxel), then at most
    ``cfg.max_points`` drawn with the seed ``(cfg.seed, frame)``."""
    pts = np.asarray(points_mm, dtype=np.float64)
    if pts.size == 0:
        pts = pts.reshape(0, 3)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_mm: expected shape (N, 3) (world points, mm), got {pts.shape}")
    pts = pts[np.isfinite(pts).all(axis=1)]
    if cfg.voxel_mm > 0 and len(pts):
        import open3d as o3d

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        pts = np.asarray(pc.voxel_down_sample(cfg.voxel_mm).points, dtype=np.float64)
    if len(pts) > cfg.max_points:
        rng = np.random.default_rng([cfg.seed, max(int(frame), 0)])
        pts = pts[np.sort(rng.choice(len(pts), cfg.max_points, replace=False))]
    return pts


def thorax_from_cloud(
    points_mm: np.ndarray,
    sizes: UpperBodySizes | torch.Tensor,
    cameras_mm: np.ndarray | None,
    *,
    flip: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """A first guess of the thorax pose from a body's cloud ``(N, 3)`` (world mm, Z up).

    The top of the head (the 99.5th percentile of height) less the head's height above IJ in
    ``sizes`` gives IJ's height; the chest (the points from 50 to 350 mm below it) gives the
    horizontal centre (median) and, by its principal axes, the shoulders' line (thorax Z); the
    thorax faces (X) the side of the chest where the cameras are (world +Y without cameras, the
    synthetic scenes' convention), or the other with ``flip``.

    Returns:
        ``(R_world_thorax (3, 3), IJ (3,) mm)``, float64.
    """
    pts = np.asarray(points_mm, dtype=np.float64)
    s = as_size_tensor(sizes).detach().cpu().numpy()
    head_top = s[size_index("head_centre_mm.y")] + s[size_index("head_radius_mm")]
    top = float(np.quantile(pts[:, 2], 0.995))
    ij_z = top - head_top
    band = pts[(pts[:, 2] < ij_z - 50.0) & (pts[:, 2] > ij_z - 350.0)]
    if len(band) < 10:
        band = pts
    c = np.median(band[:, :2], axis=0)
    d = band[:, :2] - c
    _, v = np.linalg.eigh(d.T @ d / max(len(d), 1))
    forward = v[:, 0]  # the chest's thin direction
    toward = (
        np.mean(np.asarray(cameras_mm, dtype=np.float64)[:, :2], axis=0) - c
        if cameras_mm is not None and len(cameras_mm)
        else np.array([0.0, 1.0])  # no cameras: +Y, where the synthetic scenes face
    )
    if forward @ toward < 0:
        forward = -forward
    if flip:
        forward = -forward
    x = np.array([forward[0], forward[1], 0.0])
    y = np.array([0.0, 0.0, 1.0])
    R = np.stack([x, y, np.cross(x, y)], axis=1)
    depth = -s[size_index("torso_centre_mm.x")]  # IJ lies in front of the torso's centre
    ij = np.array([c[0] + depth * forward[0], c[1] + depth * forward[1], ij_z])
    return R, ij


def _rotvec(R: np.ndarray) -> torch.Tensor:
    """The rotation vector ``(3,)`` of ``R (3, 3)``. Written out rather than
    :func:`armtrack.limits.rotations.quaternion_to_axis_angle`, whose result differs from it at
    the 1e-17 level: enough to move the search's refinement to another nearby optimum, so the
    measured results (README) are kept reproducible."""
    q = matrix_to_quaternion(torch.as_tensor(R, dtype=torch.float64))
    w = q[..., 0].clamp(-1.0, 1.0)
    angle = 2.0 * torch.atan2(torch.linalg.vector_norm(q[..., 1:], dim=-1), w)
    n = torch.linalg.vector_norm(q[..., 1:], dim=-1, keepdim=True)
    return torch.where(
        n > 1e-12, q[..., 1:] / n.clamp_min(1e-12) * angle[..., None], 0 * q[..., 1:]
    )


def _total(terms: dict[str, torch.Tensor]) -> torch.Tensor:
    return sum(terms.values())  # type: ignore[return-value]


def search_upper_body(
    points_mm: torch.Tensor,
    sizes: torch.Tensor,
    limits: Any | None,
    cfg: UpperTrackConfig,
    *,
    viewpoints_mm: torch.Tensor | None = None,
) -> UpperFitResult:
    """Whole-body initialisation of one frame without a warm start (module docstring, step 2).

    Returns:
        The refined pairs' :class:`UpperFitResult` sorted by objective (element 0 the winner).
    """
    fcfg = dataclasses.replace(cfg.fit, max_iter=cfg.search_max_iter)
    pts_np = points_mm.detach().cpu().numpy()
    cams = None if viewpoints_mm is None else viewpoints_mm.detach().cpu().numpy()
    neutral = UpperBodyParams.neutral()
    flips = (False, True) if cfg.facing == "both" else (False,)
    starts = []
    for flip in flips:
        R, ij = thorax_from_cloud(pts_np, sizes, cams, flip=flip)
        starts.append(
            UpperBodyParams(
                _rotvec(R),
                torch.as_tensor(ij),
                neutral.shoulder_q,
                neutral.elbow_rad,
                neutral.pronation_rad,
            )
        )
    kw = {"viewpoints_mm": viewpoints_mm}
    thorax = fit_upper_body(
        points_mm, UpperBodyParams.stack(starts), sizes, limits, fcfg, free=_THORAX_FREE, **kw
    )
    base = thorax.params[thorax.best]
    q_grid, b_grid = search_grid(cfg)
    G = q_grid.shape[0]
    best: list[tuple[torch.Tensor, torch.Tensor]] = []
    with torch.no_grad():
        for side in range(2):
            q = base.shoulder_q.expand(G, 2, 4).clone()
            b = base.elbow_rad.expand(G, 2).clone()
            q[:, side] = q_grid
            b[:, side] = b_grid
            cand = UpperBodyParams(
                base.thorax_rotvec.expand(G, 3),
                base.thorax_translation_mm.expand(G, 3),
                q,
                b,
                base.pronation_rad.expand(G, 2),
            )
            scores = torch.cat(
                [
                    _total(
                        evaluate_upper_body(points_mm, cand[i : i + 48], sizes, limits, fcfg, **kw)
                    )
                    for i in range(0, G, 48)
                ]
            )
            top = torch.argsort(scores, stable=True)[: min(cfg.search_keep, G)]
            best.append((q_grid[top], b_grid[top]))
    pairs = []
    for i in range(best[0][0].shape[0]):
        for j in range(best[1][0].shape[0]):
            pairs.append(
                UpperBodyParams(
                    base.thorax_rotvec,
                    base.thorax_translation_mm,
                    torch.stack((best[0][0][i], best[1][0][j])),
                    torch.stack((best[0][1][i], best[1][1][j])),
                    base.pronation_rad,
                )
            )
    # the pairs refined on the data alone, each arm moved to the exact equivalent the priors
    # like best (a prior-bound refinement could not cross to it), then refined with the priors
    free_cfg = dataclasses.replace(fcfg, use_limits=False)
    data_only = fit_upper_body(points_mm, UpperBodyParams.stack(pairs), sizes, None, free_cfg, **kw)
    preferred, _ = prefer_equivalents(data_only.params, limits, fcfg)
    res = fit_upper_body(points_mm, preferred, sizes, limits, fcfg, **kw)
    order = torch.argsort(res.objective, stable=True)
    return _select(res, order)


def _select(res: UpperFitResult, index: torch.Tensor) -> UpperFitResult:
    """The elements ``index`` of a result, in that order."""
    sel = index.tolist()
    return UpperFitResult(
        params=res.params[index],
        pose=res.pose[index],
        objective=res.objective[index],
        terms={k: v[index] for k, v in res.terms.items()},
        iterations=res.iterations[index],
        status=tuple(res.status[i] for i in sel),
        time_s=res.time_s,
    )


def _twisted(q: torch.Tensor, angle_deg: float) -> torch.Tensor:
    """``q (4,)`` turned about the upper arm (its local x) by ``angle_deg``."""
    rx = torch.zeros(3, dtype=q.dtype)
    rx[0] = math.radians(angle_deg)
    return quaternion_multiply(q, axis_angle_to_quaternion(rx))


class UpperBodyTracker:
    """Fits one frame after another (module docstring); the state is the last frame's
    parameters and whether the next frame needs a search.

    Args:
        sizes: the body sizes (fixed while tracking; see
            :mod:`armtrack.tracker.fitting.upper_calibrate`).
        cfg: the tracking settings.
        limits: the right-shoulder prior serving both arms: a
            :class:`armtrack.limits.model.JointLimitModel` or a baseline
            :class:`~armtrack.tracker.fitting.shoulder_prior.ShoulderPrior` (``None`` only with
            ``cfg.fit.use_limits=False`` or ``cfg.fit.shoulder_prior=False``); ``limit_field``
            is reported for a learned model (NaN otherwise), with or without ``use_limits``.
        viewpoints_mm: ``(C, 3)`` camera centres (the search's facing, the model → data term).
    """

    def __init__(
        self,
        sizes: UpperBodySizes | torch.Tensor,
        cfg: UpperTrackConfig | None = None,
        limits: Any | None = None,
        *,
        viewpoints_mm: np.ndarray | None = None,
    ) -> None:
        self.cfg = UpperTrackConfig() if cfg is None else cfg
        if self.cfg.fit.use_limits and self.cfg.fit.shoulder_prior and limits is None:
            raise ValueError(
                "use_limits=True needs a right-shoulder joint-limit model (limits=...); "
                "pass one, set fit.shoulder_prior=False or fit.use_limits=False"
            )
        self.sizes = as_size_tensor(sizes).detach()
        self.limits = limits
        self.fit_limits = limits if self.cfg.fit.use_limits else None
        self.viewpoints = (
            None
            if viewpoints_mm is None
            else torch.as_tensor(np.asarray(viewpoints_mm), dtype=torch.float64)
        )
        self.last: UpperBodyParams | None = None
        self.need_search = True

    def _unexplained(self, pts: torch.Tensor, res: UpperFitResult, i: int) -> float:
        with torch.no_grad():
            d = nearest_part_distances(pts, res.pose[i : i + 1])[0][0]
        return float((d.abs() > self.cfg.lost_distance_mm).double().mean())

    def _warm(self, pts: torch.Tensor) -> tuple[UpperFitResult, int]:
        cfg, last = self.cfg, self.last
        assert last is not None
        starts = [last]
        for side in range(2):
            if abs(math.degrees(float(last.elbow_rad[side]))) < cfg.straight_below_deg:
                for a in cfg.straight_twists_deg:
                    q = last.shoulder_q.clone()
                    q[side] = _twisted(q[side], a)
                    starts.append(dataclasses.replace(last, shoulder_q=q))
        fcfg = dataclasses.replace(cfg.fit, max_iter=cfg.warm_max_iter)
        res = fit_upper_body(
            pts,
            UpperBodyParams.stack(starts),
            self.sizes,
            self.fit_limits,
            fcfg,
            viewpoints_mm=self.viewpoints,
        )
        best = int(torch.argmin(res.objective))
        if float(res.objective[0]) <= float(res.objective[best]) * (1.0 + cfg.tie_tolerance):
            best = 0
        res = _select(res, torch.tensor([best]))
        preferred, changed = prefer_equivalents(res.params, self.fit_limits, cfg.fit)
        if not bool(changed.any()):
            return res, len(starts)
        alt = fit_upper_body(
            pts, preferred, self.sizes, self.fit_limits, fcfg, viewpoints_mm=self.viewpoints
        )
        return (alt if float(alt.objective[0]) < float(res.objective[0]) else res), len(starts) + 1

    def _search(self, pts: torch.Tensor) -> UpperFitResult:
        res = search_upper_body(
            pts, self.sizes, self.fit_limits, self.cfg, viewpoints_mm=self.viewpoints
        )
        return _select(res, torch.tensor([0]))

    def step(self, frame: int, points_mm: np.ndarray) -> UpperFramePose:
        """Fit one frame's cloud ``(N, 3)`` (world mm, background removed); never raises on bad
        data (the row's status says what happened).

        Raises:
            ValueError: ``points_mm`` not of shape ``(N, 3)`` (a caller's mistake, not data).
        """
        cfg = self.cfg
        t0 = time.perf_counter()
        pts_np = prepare_points(points_mm, cfg, frame)
        n = len(pts_np)
        if n < cfg.min_points:
            self.need_search = True
            return self._record(frame, self.last, None, "no_data", "carry", n, 0, math.nan, t0)
        pts = torch.as_tensor(pts_np, dtype=torch.float64)
        try:
            if self.need_search or self.last is None:
                res, init = self._search(pts), "search"
                starts = cfg.search_keep**2
            else:
                (res, starts), init = self._warm(pts), "warm"
            un = self._unexplained(pts, res, 0)
            status = "ok"
            if un > cfg.lost_fraction and init == "warm":
                alt = self._search(pts)
                starts += cfg.search_keep**2
                un_alt = self._unexplained(pts, alt, 0)
                if un_alt < un:
                    res, un, init = alt, un_alt, "search"
                status = "reinit" if un <= cfg.lost_fraction else "lost"
            elif un > cfg.lost_fraction:
                status = "lost"
        except (RuntimeError, ValueError) as err:  # a numerical failure: never stop the sequence
            log.warning("frame %s: the fit failed (%s); searching on the next frame", frame, err)
            self.need_search = True
            return self._record(frame, self.last, None, "lost", "failed", n, 0, math.nan, t0)
        self.need_search = status == "lost"
        self.last = res.params[0].detach()
        return self._record(frame, self.last, res, status, init, n, starts, un, t0)

    def _record(
        self,
        frame: int,
        params: UpperBodyParams | None,
        res: UpperFitResult | None,
        status: str,
        init: str,
        n: int,
        starts: int,
        unexplained: float,
        t0: float,
    ) -> UpperFramePose:
        nan = math.nan
        if params is None:
            q = ((nan,) * 4,) * 2
            return UpperFramePose(
                frame, status, init, (nan,) * 3, (nan,) * 3, q, (nan, nan), (nan, nan),
                ((nan,) * 3,) * 6, nan, {}, nan, (nan, nan), n, starts, 0,
                time.perf_counter() - t0,
            )  # fmt: skip
        with torch.no_grad():
            pose = forward_upper_body(params, self.sizes)
        field = (nan, nan)
        if isinstance(self.limits, JointLimitModel):  # the learned field (baselines have none)
            with torch.no_grad():
                field = tuple(float(v) for v in self.limits.field(params.shoulder_q))  # type: ignore[assignment]
        terms = {} if res is None else {k: float(v[0]) for k, v in res.terms.items()}

        def tup(t: torch.Tensor) -> tuple[float, ...]:
            return tuple(float(x) for x in t.reshape(-1))

        return UpperFramePose(
            frame=int(frame),
            status=status,
            init=init,
            thorax_rotvec_rad=tup(params.thorax_rotvec),  # type: ignore[arg-type]
            thorax_translation_mm=tup(params.thorax_translation_mm),  # type: ignore[arg-type]
            shoulder_quaternion_wxyz=(tup(params.shoulder_q[0]), tup(params.shoulder_q[1])),
            elbow_flexion_deg=tup(torch.rad2deg(params.elbow_rad)),  # type: ignore[arg-type]
            pronation_deg=tup(torch.rad2deg(params.pronation_rad)),  # type: ignore[arg-type]
            joints_mm=tuple(tup(j) for j in pose.joints_mm),  # type: ignore[arg-type]
            objective=float(sum(terms.values())) if terms else nan,
            terms=terms,
            unexplained=float(unexplained),
            limit_field=field,  # type: ignore[arg-type]
            n_points=n,
            starts=starts,
            iterations=0 if res is None else int(res.iterations[0]),
            fit_time_s=time.perf_counter() - t0,
        )


def track_upper_clouds(
    clouds: Iterable[tuple[int, np.ndarray]],
    sizes: UpperBodySizes | torch.Tensor,
    cfg: UpperTrackConfig | None = None,
    limits: Any | None = None,
    *,
    viewpoints_mm: np.ndarray | None = None,
    on_frame: Callable[[UpperFramePose], None] | None = None,
) -> list[UpperFramePose]:
    """Track every ``(frame, points (N, 3) world mm)`` in order with one :class:`UpperBodyTracker`."""
    tracker = UpperBodyTracker(sizes, cfg, limits, viewpoints_mm=viewpoints_mm)
    out = []
    for frame, pts in clouds:
        rec = tracker.step(frame, pts)
        out.append(rec)
        if on_frame is not None:
            on_frame(rec)
    return out
