"""Tracking a sequence: clouds in, one fitted arm pose per frame out, with metrics against truth.

:func:`track_clouds` runs :func:`armtrack.tracker.fitting.arm_fit.fit_arm` frame after frame, each frame warm-started
from the previous result (after the optional clamp into the valid set, see
:class:`armtrack.tracker.fitting.arm_fit.FitConfig`). The first frame is initialised from the scene's truth or by
:func:`armtrack.tracker.fitting.arm_fit.search_initial_pose` (``FitConfig.init``); a frame with fewer than
``min_points`` arm points gets status ``no_data`` and carries the previous pose over; after a
``diverged`` frame the next one is initialised again by search. Nothing raises mid-sequence.

:func:`armtrack.tracker.stages.track_scene` does the same for a rendered scene folder and writes
the run's files.

Metrics (:func:`sequence_metrics`): the **twist error** is ``|τ(est) − τ(true)|`` wrapped to
``[0°, 180°]``, with ``τ`` the twist of :func:`armtrack.limits.rotations.decompose_swing_twist`; a frame is
**inverted** when its twist error exceeds 90° or its estimated elbow flexion is negative (the
half-turned solution of the module docstring of :mod:`armtrack.tracker.fitting.arm_fit`). Joint errors are Euclidean
distances in mm in the world.

:func:`synthetic_arm_cloud` samples a cloud from the true body surface (arm and torso, noise and
outliers), for tests and benchmarks that should not depend on stereo.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from pydantic import Field
from pydantic.dataclasses import dataclass as pydantic_dataclass

from armtrack.config import STRICT
from armtrack.tracker.fitting.arm_fit import (
    ArmObjective,
    FitConfig,
    fit_arm,
    search_initial_pose,
    select_arm_points,
)
from armtrack.tracker.fitting.body import ArmBody
from armtrack.tracker.fitting.kinematics import forward_kinematics
from armtrack.tracker.sensing.stereo import StereoConfig

__all__ = [
    "POSES_FORMAT",
    "FramePose",
    "SequenceTracker",
    "TrackConfig",
    "sequence_metrics",
    "synthetic_arm_cloud",
    "track_clouds",
    "twist_deg",
]

log = logging.getLogger(__name__)

POSES_FORMAT = "armtrack-track-poses"


@pydantic_dataclass(config=STRICT)
class TrackConfig:
    """A tracking run: the per-frame fit, the stereo clouds and the outputs."""

    fit: FitConfig = dataclasses.field(default_factory=FitConfig)
    """How each frame is fitted (priors, kernel, optimiser, initialisation)."""
    stereo: StereoConfig = dataclasses.field(default_factory=StereoConfig)
    """Stereo and cloud filtering, when the clouds are computed here (not with ``--clouds``)."""
    cache_clouds: bool = True
    """Save the computed clouds as ``OUT/clouds/<frame:06d>.ply`` and reuse them on a re-run."""
    figures: bool = True
    """Write the figures (overlays, 3-D view, errors against frame)."""
    overlay_frames: tuple[int, ...] = ()
    """Frames drawn over the camera images; empty: first, a middle and the last frame."""
    inverted_twist_deg: float = Field(90.0, gt=0.0, le=180.0)
    """A frame whose twist error exceeds this counts as inverted (as does a negative flexion)."""
    min_flexion_for_twist_deg: float = Field(30.0, ge=0.0)
    """Twist errors are also summarised on the frames whose true flexion is at least this."""


@dataclass(frozen=True)
class FramePose:
    """The tracker's answer for one frame (units in the names; quaternion (w, x, y, z)).

    ``status`` is one of :data:`armtrack.tracker.fitting.arm_fit.STATUSES`; ``no_data`` frames carry the previous pose
    (NaN when there is none). ``limit_field`` is ``model.field(q)`` (``>= 1`` inside the learned
    range; NaN without a model).
    """

    frame: int
    shoulder_quaternion_wxyz: tuple[float, float, float, float]
    elbow_flexion_deg: float
    shoulder_mm: tuple[float, float, float]
    elbow_mm: tuple[float, float, float]
    wrist_mm: tuple[float, float, float]
    cost: float
    data_cost: float
    shoulder_prior: float
    elbow_prior: float
    limit_field: float
    iterations: int
    status: str
    n_points: int
    init: str
    fit_time_s: float

    def to_dict(self) -> dict[str, Any]:
        return {
            k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()
        }

    @classmethod
    def without_pose(
        cls, frame: int, status: str, n_points: int, init: str, fit_time_s: float
    ) -> FramePose:
        """A row for a frame that has no pose to report (every number NaN)."""
        nan3 = (math.nan,) * 3
        nan = math.nan
        return cls(
            frame,
            (nan,) * 4,
            nan,
            nan3,
            nan3,
            nan3,
            nan,
            nan,
            nan,
            nan,
            nan,
            0,
            status,
            n_points,
            init,
            fit_time_s,
        )


def twist_deg(q: np.ndarray | torch.Tensor) -> np.ndarray:
    """Twist angles in degrees ``(...)`` of shoulder quaternions ``(..., 4)`` (w, x, y, z)."""
    from armtrack.limits.rotations import decompose_swing_twist

    return decompose_swing_twist(torch.as_tensor(np.asarray(q, dtype=np.float64)))[2].numpy()


def _limit_field(model: object | None, q: torch.Tensor) -> float:
    if model is None:
        return math.nan
    # a fitted unit quaternion: unchecked (the checked path validates and syncs)
    return float(model.field(q.to(torch.float64), check=False))  # type: ignore[attr-defined]


class SequenceTracker:
    """Fits one frame after another, each warm-started from the last (see the module docstring).

    The state between frames is the last pose and whether the next frame needs a fresh
    initialisation (first frame, after a ``diverged`` one). :func:`track_clouds` is a loop over
    :meth:`step`; the tracking service keeps one per session.

    Args:
        body: the arm's sizes.
        cfg: the per-frame fit.
        limits: the :class:`armtrack.limits.model.JointLimitModel` (needed by the shoulder prior and the
            clamp; also reports ``limit_field``).
        viewpoints_mm: ``(C, 3)`` camera centres (the model → data term's visibility test).
        truth_init: ``(shoulder quaternion (4,), elbow flexion in degrees)`` of the first frame,
            used when ``cfg.init`` is ``truth`` or ``auto``.

    Raises:
        ValueError: ``cfg.init == "truth"`` without ``truth_init``, or a shoulder prior without a
            model.
    """

    def __init__(
        self,
        body: ArmBody,
        cfg: FitConfig,
        limits: object | None = None,
        *,
        viewpoints_mm: np.ndarray | None = None,
        truth_init: tuple[np.ndarray, float] | None = None,
    ) -> None:
        if cfg.init == "truth" and truth_init is None:
            raise ValueError(
                "init='truth' needs the first frame's true pose (truth_init); use 'search'"
            )
        if cfg.prior.uses_shoulder and limits is None:
            raise ValueError(f"prior='{cfg.prior}' needs a joint-limit model (limits=...)")
        self.body, self.cfg, self.limits = body, cfg, limits
        self.viewpoints_mm = viewpoints_mm
        self.truth_init = truth_init
        self.clamp_shoulder = cfg.clamp and cfg.clamp_shoulder and cfg.prior.uses_shoulder
        self.clamp_elbow = cfg.clamp and cfg.prior.uses_elbow
        self._elbow_range = (math.radians(cfg.elbow_min_deg), math.radians(cfg.elbow_max_deg))
        self.q: torch.Tensor | None = None
        """The last shoulder quaternion ``(4,)`` (``None`` before the first fitted frame)."""
        self.b: torch.Tensor | None = None
        """The last elbow flexion in radians (0-d)."""
        self.need_init = True
        self.first = True
        self.fitted = False  # whether some frame has been fitted (a no_data frame carries it)

    def step(self, frame: int, points_mm: np.ndarray, T_world_thorax: np.ndarray) -> FramePose:
        """Fit one frame's cloud ``(N, 3)`` (world mm) given the torso pose ``(4, 4)``; never raises
        on bad data (the row's status says what happened)."""
        cfg, body, limits = self.cfg, self.body, self.limits
        Tt = torch.as_tensor(np.asarray(T_world_thorax), dtype=torch.float64)
        t0 = time.perf_counter()
        init = "warm"
        first, self.first = self.first, False
        if self.need_init and first and cfg.init in ("truth", "auto") and self.truth_init:
            self.q = torch.as_tensor(np.asarray(self.truth_init[0], dtype=np.float64))
            self.b = torch.tensor(math.radians(float(self.truth_init[1])), dtype=torch.float64)
            self.need_init, init = False, "truth"
        q, b = self.q, self.b
        predicted = None if self.need_init or q is None else forward_kinematics(q, b, body, Tt)
        pts = select_arm_points(
            points_mm, body, Tt, cfg, predicted=predicted, seed=cfg.seed * 100003 + int(frame)
        )
        n = int(pts.shape[0])
        if n < cfg.min_points:
            if self.fitted and q is not None:
                pose = forward_kinematics(q, b, body, Tt)
                return _record(frame, q, b, pose, None, limits, 0, "no_data", n, "carry", t0)
            return FramePose.without_pose(frame, "no_data", n, "none", time.perf_counter() - t0)
        obj = ArmObjective(pts, body, Tt, cfg, limits, self.viewpoints_mm)
        try:
            if self.need_init or q is None:
                res = search_initial_pose(obj)[0]
                init = "search"
            else:
                res = _fit_warm(obj, q, b, cfg)
        except (RuntimeError, ValueError) as err:  # a numerical failure: never stop the sequence
            log.warning(
                "frame %s: the fit failed (%s); re-initialising on the next frame", frame, err
            )
            self.need_init = True
            if self.fitted and q is not None:
                pose = forward_kinematics(q, b, body, Tt)
                return _record(frame, q, b, pose, None, limits, 0, "diverged", n, init, t0)
            return FramePose.without_pose(frame, "diverged", n, init, time.perf_counter() - t0)
        q_new, b_new = res.shoulder_q[0], res.elbow_rad[0]
        status = res.status[0]
        if self.clamp_shoulder and float(terms_outside(res)) > 0:
            q_new = limits.project(q_new, method="gradient")  # type: ignore[union-attr]
        if self.clamp_elbow:
            b_new = b_new.clamp(*self._elbow_range)
        changed = not (
            torch.equal(q_new, res.shoulder_q[0]) and torch.equal(b_new, res.elbow_rad[0])
        )
        terms = obj(q_new[None], b_new[None]) if changed else res.terms
        self.need_init = status == "diverged"  # then the next frame starts again from a search
        self.q, self.b = q_new, b_new
        self.fitted = True
        return _record(
            frame,
            q_new,
            b_new,
            terms.pose[0],
            terms,
            limits,
            int(res.iterations[0]),
            status,
            n,
            init,
            t0,
        )


def track_clouds(
    clouds: Iterable[tuple[int, np.ndarray]],
    body: ArmBody,
    T_world_thorax: Callable[[int], np.ndarray] | np.ndarray,
    cfg: FitConfig,
    limits: object | None = None,
    *,
    viewpoints_mm: np.ndarray | None = None,
    truth_init: tuple[np.ndarray, float] | None = None,
    on_frame: Callable[[FramePose], None] | None = None,
) -> list[FramePose]:
    """Fit every frame of a sequence in order with one :class:`SequenceTracker`.

    Args:
        clouds: ``(frame, points (N, 3) world mm)`` in tracking order.
        body, cfg, limits, viewpoints_mm, truth_init: as for :class:`SequenceTracker`.
        T_world_thorax: the known torso pose ``(4, 4)``, or a function of the frame giving it.
        on_frame: called with each frame's result as soon as it is known (progress bars).

    Returns:
        One :class:`FramePose` per input frame.
    """
    tracker = SequenceTracker(body, cfg, limits, viewpoints_mm=viewpoints_mm, truth_init=truth_init)
    out: list[FramePose] = []
    for frame, pts_np in clouds:
        T = T_world_thorax(frame) if callable(T_world_thorax) else T_world_thorax
        rec = tracker.step(frame, pts_np, np.asarray(T))
        out.append(rec)
        if on_frame is not None:
            on_frame(rec)
    return out


def _fit_warm(obj: ArmObjective, q: torch.Tensor, b: torch.Tensor, cfg: FitConfig) -> Any:
    """The warm-started fit of one frame, with extra twist hypotheses near a straight elbow.

    When the previous flexion is within ``cfg.straight_below_deg`` of straight, the twist was not
    observable there, so the fit also starts from the warm start turned about the upper arm by
    each of ``cfg.straight_twists_deg``; the lowest objective wins, but the warm start keeps the
    frame unless another start beats it by more than ``cfg.tie_tolerance`` (relative): between
    equally good answers — a pose and its half-turned twin — the tracker stays on its branch.
    With the shoulder prior on, a twisted start outside the learned range is turned back to the
    first of ``cfg.straight_twist_fractions`` of its twist that lies inside, or dropped: an
    impossible start only spends iterations crawling back to the boundary.
    """
    from armtrack.limits.rotations import axis_angle_to_quaternion, quaternion_multiply

    starts_q, starts_b = [q], [b]
    if abs(math.degrees(float(b))) < cfg.straight_below_deg and cfg.straight_twists_deg:
        twists = torch.tensor(cfg.straight_twists_deg, dtype=q.dtype)
        prior = obj.shoulder_prior
        fractions = cfg.straight_twist_fractions if prior is not None else (1.0,)
        # (T, F): each twist at each fraction, in the listed order
        angles = twists[:, None] * torch.tensor(fractions or (1.0,), dtype=q.dtype)
        rx = torch.zeros(*angles.shape, 3, dtype=q.dtype)
        rx[..., 0] = torch.deg2rad(angles)
        cand = quaternion_multiply(q.expand(*angles.shape, 4), axis_angle_to_quaternion(rx))
        if prior is None:
            starts_q.extend(cand[:, 0])
        else:
            # impossible poses are not tried: each twist turned back to the first listed
            # fraction inside the learned range, or dropped when none is
            inside = prior.signed_residual(cand.reshape(-1, 4)).reshape(angles.shape) < 0
            first = torch.argmax(inside.to(torch.int8), dim=-1)
            for i in torch.nonzero(inside.any(-1)).flatten().tolist():
                starts_q.append(cand[i, int(first[i])])
        starts_b.extend([b] * (len(starts_q) - 1))
    res = fit_arm(obj, torch.stack(starts_q), torch.stack(starts_b))
    if len(starts_q) == 1:
        return res
    cost = res.best_cost
    best = int(torch.argmin(cost))
    if float(cost[0]) <= float(cost[best]) * (1.0 + cfg.tie_tolerance):
        best = 0
    return res[best]


def terms_outside(res: Any) -> float:
    """The shoulder prior of a one-element :class:`armtrack.tracker.fitting.arm_fit.FitResult` (> 0: outside the range)."""
    return float(res.terms.shoulder_prior.reshape(-1)[0])


def _record(
    frame: int,
    q: torch.Tensor,
    b: torch.Tensor,
    pose: Any,
    terms: Any,
    limits: object | None,
    iterations: int,
    status: str,
    n_points: int,
    init: str,
    t0: float,
) -> FramePose:
    def v3(x: torch.Tensor) -> tuple[float, float, float]:
        return tuple(float(c) for c in x.detach().reshape(3))  # type: ignore[return-value]

    def t(name: str) -> float:
        return math.nan if terms is None else float(getattr(terms, name).reshape(-1)[0])

    return FramePose(
        frame=int(frame),
        shoulder_quaternion_wxyz=tuple(float(c) for c in q.detach().reshape(4)),  # type: ignore[arg-type]
        elbow_flexion_deg=math.degrees(float(b)),
        shoulder_mm=v3(pose.shoulder_mm),
        elbow_mm=v3(pose.elbow_mm),
        wrist_mm=v3(pose.wrist_mm),
        cost=t("total"),
        data_cost=t("data"),
        shoulder_prior=t("shoulder_prior"),
        elbow_prior=t("elbow_prior"),
        limit_field=_limit_field(limits, q.detach()),
        iterations=int(iterations),
        status=status,
        n_points=int(n_points),
        init=init,
        fit_time_s=time.perf_counter() - t0,
    )


def sequence_metrics(
    poses: Sequence[FramePose],
    truth: Any,
    *,
    inverted_twist_deg: float = 90.0,
    min_flexion_for_twist_deg: float = 30.0,
) -> dict[str, Any]:
    """Errors of tracked poses against a scene's truth (:class:`armtrack.tracker.synthetic.scene_dir.SceneTruth`).

    Returns:
        ``frames``, ``inverted_fraction``, ``inverted_frames``, ``twist_error_deg_median`` /
        ``_p95`` (all frames with a pose), the same on frames with true flexion ≥
        ``min_flexion_for_twist_deg`` (``twist_error_deg_median_flexed``, ``_p95_flexed``,
        ``inverted_fraction_flexed``, ``frames_flexed``), ``elbow_error_mm_median``, ``wrist_error_mm_median`` (and ``_p95``),
        ``elbow_flexion_error_deg_median``, ``fit_fps`` and the count per status.
    """
    rows = [p for p in poses if np.isfinite(p.elbow_flexion_deg)]
    idx = [truth.index(p.frame) for p in rows]
    out: dict[str, Any] = {"frames": len(poses)}
    statuses: dict[str, int] = {}
    for p in poses:
        statuses[p.status] = statuses.get(p.status, 0) + 1
    out["status_counts"] = statuses
    fit_time = sum(p.fit_time_s for p in poses)
    out["fit_fps"] = len(poses) / fit_time if fit_time > 0 else math.nan
    out["fit_time_s_mean"] = fit_time / max(len(poses), 1)
    if not rows:
        for k in (
            "inverted_fraction",
            "twist_error_deg_median",
            "twist_error_deg_p95",
            "elbow_error_mm_median",
            "wrist_error_mm_median",
        ):
            out[k] = math.nan
        out["inverted_frames"] = []
        return out
    q_est = np.array([p.shoulder_quaternion_wxyz for p in rows])
    q_true = truth.shoulder_q[idx]
    d = twist_deg(q_est) - twist_deg(q_true)
    tw_err = np.abs((d + 180.0) % 360.0 - 180.0)
    flex_est = np.array([p.elbow_flexion_deg for p in rows])
    flex_true = truth.elbow_flexion_deg[idx]
    inverted = (tw_err > inverted_twist_deg) | (flex_est < 0)
    elbow_err = np.linalg.norm(np.array([p.elbow_mm for p in rows]) - truth.elbow_mm[idx], axis=1)
    wrist_err = np.linalg.norm(np.array([p.wrist_mm for p in rows]) - truth.wrist_mm[idx], axis=1)
    flexed = flex_true >= min_flexion_for_twist_deg
    out.update(
        inverted_fraction=float(inverted.mean()),
        inverted_frames=[int(rows[i].frame) for i in np.flatnonzero(inverted)],
        twist_error_deg_median=float(np.median(tw_err)),
        twist_error_deg_p95=float(np.percentile(tw_err, 95)),
        frames_flexed=int(flexed.sum()),
        inverted_fraction_flexed=float(inverted[flexed].mean()) if flexed.any() else math.nan,
        twist_error_deg_median_flexed=float(np.median(tw_err[flexed]))
        if flexed.any()
        else math.nan,
        twist_error_deg_p95_flexed=float(np.percentile(tw_err[flexed], 95))
        if flexed.any()
        else math.nan,
        elbow_error_mm_median=float(np.median(elbow_err)),
        wrist_error_mm_median=float(np.median(wrist_err)),
        wrist_error_mm_p95=float(np.percentile(wrist_err, 95)),
        elbow_flexion_error_deg_median=float(np.median(np.abs(flex_est - flex_true))),
        per_frame={
            "frame": [int(p.frame) for p in rows],
            "twist_error_deg": tw_err.round(3).tolist(),
            "elbow_error_mm": elbow_err.round(3).tolist(),
            "wrist_error_mm": wrist_err.round(3).tolist(),
            "elbow_flexion_deg": flex_est.round(3).tolist(),
            "true_elbow_flexion_deg": flex_true.round(3).tolist(),
        },
    )
    return out


def synthetic_arm_cloud(
    shoulder_q: np.ndarray,
    elbow_flexion_deg: float,
    body: ArmBody,
    T_world_thorax: np.ndarray,
    *,
    n_points: int = 1500,
    noise_mm: float = 2.0,
    outlier_fraction: float = 0.05,
    torso_points: int = 300,
    viewpoints_mm: np.ndarray | None = None,
    seed: int = 0,
) -> np.ndarray:
    """A cloud ``(M, 3)`` float64 (world mm) sampled from the true body surface.

    Points are drawn uniformly on the upper-arm and forearm capsules' cylinders and the hand
    ellipsoid (kept only where the normal faces one of ``viewpoints_mm``, when given), plus
    ``torso_points`` on the torso ellipsoid's front, Gaussian noise of ``noise_mm`` and a fraction
    of outliers uniform in a box around the arm.
    """
    rng = np.random.default_rng(seed)
    T = torch.as_tensor(np.asarray(T_world_thorax, dtype=np.float64))
    pose = forward_kinematics(
        torch.as_tensor(np.asarray(shoulder_q, dtype=np.float64)),
        torch.tensor(math.radians(elbow_flexion_deg), dtype=torch.float64),
        body,
        T,
    )
    pts, nrm = [], []
    segs = (
        (
            pose.shoulder_mm,
            pose.R_world_upper,
            body.upper_arm.length_mm,
            body.upper_arm.radius_mm,
            0.5,
        ),
        (pose.elbow_mm, pose.R_world_fore, body.forearm.length_mm, body.forearm.radius_mm, 0.3),
    )
    for a, R, L, r, share in segs:
        n = int(n_points * share)
        t = rng.uniform(0, L, n)
        phi = rng.uniform(0, 2 * np.pi, n)
        local_n = np.stack([np.zeros(n), np.cos(phi), np.sin(phi)], 1)
        local = np.stack([t, r * np.cos(phi), r * np.sin(phi)], 1)
        Rn = R.numpy()
        pts.append(a.numpy() + local @ Rn.T)
        nrm.append(local_n @ Rn.T)
    n = n_points - sum(len(p) for p in pts)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    semi = np.asarray(body.hand.semi_axes_mm)
    Rf = pose.R_world_fore.numpy()
    pts.append(pose.hand_mm.numpy() + (u * semi) @ Rf.T)
    nrm.append((u / semi) @ Rf.T)
    P, N = np.concatenate(pts), np.concatenate(nrm)
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    if viewpoints_mm is not None and len(viewpoints_mm):
        vp = np.asarray(viewpoints_mm, dtype=np.float64).reshape(-1, 3)
        to_cam = vp[None] - P[:, None]
        cos = (N[:, None] * to_cam).sum(-1) / np.linalg.norm(to_cam, axis=-1)
        P = P[cos.max(1) > 0.0]
    Tn = T.numpy()
    if torso_points:
        u = rng.normal(size=(torso_points, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        u[:, 0] = np.abs(u[:, 0])  # the front (thorax +X)
        local = np.asarray(body.torso.centre_mm) + u * np.asarray(body.torso.semi_axes_mm)
        P = np.concatenate([P, local @ Tn[:3, :3].T + Tn[:3, 3]])
    P = P + rng.normal(scale=noise_mm, size=P.shape)
    n_out = round(outlier_fraction * len(P))
    if n_out:
        c = pose.elbow_mm.numpy()
        P = np.concatenate([P, c + rng.uniform(-400, 400, size=(n_out, 3))])
    return P
