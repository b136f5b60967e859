"""The twist trap: a straight arm that twists unseen, then bends — its truth, clouds and scene.

With the elbow straight, turning the upper arm about its own axis (shoulder twist ``τ``) and
turning the forearm about the same axis (pronation ``π``) are one motion: the hand frame is
``R_upper · Ry(β) · Rx(−π)`` (:mod:`armtrack.tracker.fitting.upper_kinematics`), which at
``β = 0`` is ``S · REST · Rx(τ − π)``. The trap turns ``τ`` by ``straight_twist_deg`` while ``π``
follows by the same amount, so the hand keeps its world orientation and no surface moves; then
the elbow bends, and the twist shows. A tracker that kept the old twist now sees the forearm
bend ``Δτ`` away from where it expects it; the nearest explanation, for ``Δτ > 90°``, is the arm
half-turned (``τ − 180°``) with the elbow bent backwards: the trap of
``sample_scenes/upper_inverted_arm``. Joint limits should rule that explanation out.

Frames of :func:`twist_trap` (``F`` in all, ``S`` straight, linear in the frame number)::

    0 … S−1   elbow 0°, τ: τ₀ → τ₀ + Δ, π: −Δ/2 → +Δ/2 (the hand's orientation constant)
    S … F−1   τ and π held, elbow 0° → flex_to_deg (reached on the last frame)

The twist ``τ₀ … τ₀ + Δ`` is centred in the default synthetic subject's twist range at the
arm's swing (:class:`armtrack.limits.synth.SyntheticSubject`), so the true motion is valid under
the limits. The other arm hangs a little forward with a bent elbow; the thorax stands still,
facing the cameras (world frame of the synthetic scenes: mm, Z up, the subject faces +Y, IJ near
``(0, 0, 50)``); the seed moves both a little.

Example:
    >>> trap = twist_trap(elevation_deg=40, straight_twist_deg=120, frames=12)
    >>> trap.n_frames, trap.straight_frames, trap.flex_frames
    (12, (0, 1, 2, 3, 4, 5), (6, 7, 8, 9, 10, 11))
    >>> round(trap.twist_end_deg - trap.twist_start_deg)
    120
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from armtrack.limits.rotations import canonical_quaternion, compose_swing_twist
from armtrack.limits.synth import SyntheticSubject
from armtrack.tracker.fitting.upper_body import UpperBodySizes
from armtrack.tracker.fitting.upper_kinematics import SIDES, UpperBodyParams, forward_upper_body
from armtrack.tracker.fitting.upper_metrics import OBSERVABLE_FLEXION_DEG, UpperBodyTrack
from armtrack.tracker.fitting.upper_objective import UpperFitConfig

__all__ = [
    "DEFAULT_CAMERAS_MM",
    "DEFAULT_IJ_MM",
    "TwistTrap",
    "trap_clouds",
    "trap_scene_mapping",
    "twist_trap",
]

#: IJ's world position (mm) of the synthetic upper-body scenes (``sample_scenes/upper_*``).
DEFAULT_IJ_MM = (0.0, 0.0, 50.0)
#: Camera centres (mm, world) of ``configs/rigs/default.yaml`` (and ``tiny.yaml``): two pairs in
#: front of the subject, which faces +Y.
DEFAULT_CAMERAS_MM = (
    (1449.5, 1766.6, 350.0),
    (1244.8, 1910.0, 350.0),
    (-531.9, 2065.4, 350.0),
    (-758.5, 1959.8, 350.0),
)
#: ``R_world_thorax`` at yaw 0: thorax X (forward) = world +Y, Y (up) = +Z, Z (right) = +X.
_R_WORLD_THORAX_0 = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
#: How far inside the subject's twist range (degrees) the trap's twist must stay at both ends.
_TWIST_MARGIN_DEG = 5.0


@dataclass(frozen=True)
class TwistTrap:
    """A twist trap's true motion (:func:`twist_trap`); frames are numbered ``0 … F−1``.

    Attributes:
        params: the true parameters, batch ``(F,)``, float64.
        sizes: the body sizes the motion was posed with.
        truth: the truth as an :class:`UpperBodyTrack` (``F`` rows) for the metrics.
        side: the trapped arm, ``"right"`` or ``"left"`` (the other one is the control).
        straight_frames: frames of the straight-arm twist (elbow 0°).
        flex_frames: frames of the bend that follows.
        elevation_deg, plane_deg: the trapped arm's swing, degrees.
        twist_start_deg, twist_end_deg: its twist before and after the straight phase, degrees.
        flex_to_deg: its elbow flexion on the last frame, degrees.
        cameras_mm: ``(C, 3)`` camera centres, world mm (camera-facing samples, the tracker's
            viewpoints).
    """

    params: UpperBodyParams
    sizes: UpperBodySizes
    truth: UpperBodyTrack
    side: str
    straight_frames: tuple[int, ...]
    flex_frames: tuple[int, ...]
    elevation_deg: float
    plane_deg: float
    twist_start_deg: float
    twist_end_deg: float
    flex_to_deg: float
    cameras_mm: np.ndarray

    @property
    def n_frames(self) -> int:
        return len(self.straight_frames) + len(self.flex_frames)

    @property
    def frames(self) -> tuple[int, ...]:
        return self.straight_frames + self.flex_frames

    @property
    def side_index(self) -> int:
        """Index of the trapped arm in every side dimension (:data:`SIDES`)."""
        return SIDES.index(self.side)

    def describe(self) -> str:
        """One line for messages and logs."""
        d = self.twist_end_deg - self.twist_start_deg
        return (
            f"twist trap ({self.side} arm): elevation {self.elevation_deg:g}° in plane "
            f"{self.plane_deg:g}°, {d:g}° of straight-arm twist ({self.twist_start_deg:.0f}° → "
            f"{self.twist_end_deg:.0f}°) over frames {self.straight_frames[0]}–"
            f"{self.straight_frames[-1]}, then the elbow bends to {self.flex_to_deg:g}° by "
            f"frame {self.flex_frames[-1]}"
        )


def _check_range(name: str, value: float, lo: float, hi: float, what: str) -> float:
    v = float(value)
    if not (math.isfinite(v) and lo <= v <= hi):
        raise ValueError(f"{name}: expected {what} in [{lo:g}, {hi:g}], got {value!r}")
    return v


def twist_trap(
    elevation_deg: float = 40.0,
    plane_deg: float = 45.0,
    straight_twist_deg: float = 120.0,
    flex_to_deg: float = 90.0,
    side: Literal["right", "left"] = "right",
    frames: int = 12,
    seed: int = 0,
    *,
    n_straight: int | None = None,
    twist_start_deg: float | None = None,
    sizes: UpperBodySizes | None = None,
    subject: SyntheticSubject | None = None,
    check_limits: bool = True,
) -> TwistTrap:
    """The true motion of a twist trap (module docstring), float64.

    Args:
        elevation_deg: the trapped arm's elevation from hanging, degrees.
        plane_deg: its plane of elevation (0 abduction, 90 flexion; limits.rotations), degrees.
        straight_twist_deg: the twist ``Δ`` while straight, degrees (the forearm pronates by the
            same, from ``−Δ/2`` to ``+Δ/2``).
        flex_to_deg: the elbow flexion reached on the last frame, degrees; more than
            :data:`~armtrack.tracker.fitting.upper_metrics.OBSERVABLE_FLEXION_DEG`, so that the
            end is scored.
        side: the trapped arm; the other one is the control arm.
        frames: ``F``, the number of frames (at least 4).
        seed: moves the thorax (±15° of yaw, ±80 mm) and the control arm a little.
        n_straight: ``S``, the straight frames (default ``F // 2``; at least 2, ``F − S`` ≥ 2).
        twist_start_deg: ``τ₀`` (default: ``Δ`` centred in the subject's twist range).
        sizes: the body (default :class:`UpperBodySizes`).
        subject: whose limits the truth must respect (default :class:`SyntheticSubject`).
        check_limits: refuse a motion that leaves the subject's range (``False``: allow it).

    Returns:
        :class:`TwistTrap`.

    Raises:
        ValueError: a value out of range, or (``check_limits``) a motion that leaves the
            subject's range; the message says which frames and what to change.
    """
    elevation = _check_range("elevation_deg", elevation_deg, 5.0, 170.0, "an elevation, degrees")
    plane = _check_range("plane_deg", plane_deg, -180.0, 180.0, "a plane of elevation, degrees")
    fit = UpperFitConfig()
    span_p = fit.pronation_max_deg - fit.pronation_min_deg
    delta = _check_range(
        "straight_twist_deg", straight_twist_deg, 0.0, min(span_p, 179.0), "a twist, degrees"
    )
    flex_to = _check_range(
        "flex_to_deg",
        flex_to_deg,
        OBSERVABLE_FLEXION_DEG,
        fit.elbow_max_deg,
        "an elbow flexion beyond the observable one, degrees",
    )
    if side not in SIDES:
        raise ValueError(f"side: expected one of {SIDES}, got {side!r}")
    if int(frames) != frames or frames < 4:
        raise ValueError(f"frames: expected an integer of at least 4, got {frames!r}")
    n = int(frames)
    s = n // 2 if n_straight is None else n_straight
    if int(s) != s or not 2 <= s <= n - 2:
        raise ValueError(
            f"n_straight: expected an integer in [2, {n - 2}] (frames {n}: at least two straight "
            f"and two bending frames), got {n_straight!r}"
        )
    s = int(s)
    subject = SyntheticSubject() if subject is None else subject
    sizes = UpperBodySizes() if sizes is None else sizes
    if twist_start_deg is None:
        lo, hi = (float(v) for v in subject.twist_limits_deg(elevation, plane))
        t0 = 0.5 * (lo + hi) - 0.5 * delta
    else:
        t0 = _check_range("twist_start_deg", twist_start_deg, -180.0, 180.0, "a twist, degrees")

    k = np.arange(n, dtype=np.float64)
    u = np.clip(k / (s - 1), 0.0, 1.0)  # the straight phase's fraction (1 after it)
    v = np.clip((k - (s - 1)) / (n - s), 0.0, 1.0)  # the bend's fraction (0 before it)
    arm_q = compose_swing_twist(
        torch.full((n,), elevation), torch.full((n,), plane), torch.as_tensor(t0 + delta * u)
    )
    arm_flex = flex_to * v
    arm_pron = -0.5 * delta + delta * u

    rng = np.random.default_rng([int(seed), 0x7257])
    yaw = rng.uniform(-15.0, 15.0)
    ij = np.asarray(DEFAULT_IJ_MM) + np.array([*rng.uniform(-80.0, 80.0, 2), 0.0])
    ctl = rng.uniform([5.0, 40.0, -10.0, 45.0, -10.0], [20.0, 90.0, 10.0, 80.0, 20.0])
    ctl_q = compose_swing_twist(torch.tensor(ctl[0]), torch.tensor(ctl[1]), torch.tensor(ctl[2]))

    i = SIDES.index(side)
    q = torch.empty(n, 2, 4, dtype=torch.float64)
    flex = np.empty((n, 2))
    pron = np.empty((n, 2))
    q[:, i], flex[:, i], pron[:, i] = arm_q, arm_flex, arm_pron
    q[:, 1 - i], flex[:, 1 - i], pron[:, 1 - i] = ctl_q, ctl[3], ctl[4]
    c, sn = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    R = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]]) @ _R_WORLD_THORAX_0
    params = UpperBodyParams(
        thorax_rotvec=_rotvec(R).expand(n, 3).clone(),
        thorax_translation_mm=torch.as_tensor(ij).expand(n, 3).clone(),
        shoulder_q=q,
        elbow_rad=torch.deg2rad(torch.as_tensor(flex)),
        pronation_rad=torch.deg2rad(torch.as_tensor(pron)),
    )
    if check_limits:
        margin = subject.margin_deg(q[:, i])
        bad = ~subject.contains(q).all(-1) | (margin < _TWIST_MARGIN_DEG)
        if bool(bad.any()):
            where = torch.nonzero(bad)[:, 0].tolist()
            raise ValueError(
                f"twist trap: the true motion leaves the subject's range, or comes within "
                f"{_TWIST_MARGIN_DEG:g}° of its edge, on frames {where} "
                f"(the trapped arm's smallest margin {float(margin.min()):.1f}°): with elevation "
                f"{elevation:g}° in plane {plane:g}° its twist may span "
                f"{_twist_span(subject, elevation, plane):.0f}°; lower straight_twist_deg, leave "
                "twist_start_deg unset, or pass check_limits=False"
            )
    pose = forward_upper_body(params, sizes)
    return TwistTrap(
        params=params,
        sizes=sizes,
        truth=UpperBodyTrack.from_fit(params, pose),
        side=side,
        straight_frames=tuple(range(s)),
        flex_frames=tuple(range(s, n)),
        elevation_deg=elevation,
        plane_deg=plane,
        twist_start_deg=t0,
        twist_end_deg=t0 + delta,
        flex_to_deg=flex_to,
        cameras_mm=np.asarray(DEFAULT_CAMERAS_MM, dtype=np.float64),
    )


def _twist_span(subject: SyntheticSubject, elevation: float, plane: float) -> float:
    lo, hi = subject.twist_limits_deg(elevation, plane)
    return float(hi - lo) - 2.0 * _TWIST_MARGIN_DEG


def _rotvec(R: np.ndarray) -> torch.Tensor:
    """The rotation vector ``(3,)`` (rad) of ``R (3, 3)``, float64."""
    from scipy.spatial.transform import Rotation

    return torch.as_tensor(Rotation.from_matrix(R).as_rotvec(), dtype=torch.float64)


def trap_clouds(
    trap: TwistTrap,
    *,
    noise_mm: float = 2.0,
    n_points: int = 1000,
    seed: int = 0,
    cameras_mm: np.ndarray | None = None,
    density: int = 20,
    voxel_mm: float = 25.0,
) -> list[tuple[int, np.ndarray]]:
    """Synthetic clouds of the trap from the tracker model's own surface: fast and exact.

    Per frame: the surface samples of the true pose
    (:func:`armtrack.tracker.fitting.upper_surface.surface_samples`, ``density`` 20) that are
    exposed and face at least one camera, thinned by a ``voxel_mm`` grid to an even density (the
    samples are far denser on the arms than on the torso; a scan is not) and to at most
    ``n_points`` (:func:`armtrack.tracker.fitting.upper_track.prepare_points`, seed
    ``(seed, frame)``), plus isotropic Gaussian noise of ``noise_mm`` (seed ``(seed, frame)``).
    The same arguments give the same clouds. For clouds through images and stereo, render
    :func:`trap_scene_mapping` instead (slower).

    Args:
        trap: the trap.
        noise_mm: standard deviation of the noise per coordinate, mm (0: on the surface).
        n_points: at most this many points per frame.
        seed: seeds the thinning and the noise.
        cameras_mm: ``(C, 3)`` camera centres, world mm (default the trap's).
        density: the sampling pattern's density (:func:`surface_samples`).
        voxel_mm: the thinning grid, mm.

    Returns:
        ``[(frame, points (N, 3) float64 world mm), …]`` for every frame of the trap.
    """
    from armtrack.tracker.fitting.upper_surface import surface_samples
    from armtrack.tracker.fitting.upper_track import UpperTrackConfig, prepare_points

    if not (math.isfinite(noise_mm) and noise_mm >= 0.0):
        raise ValueError(f"noise_mm: expected a non-negative number of mm, got {noise_mm!r}")
    cams = trap.cameras_mm if cameras_mm is None else np.asarray(cameras_mm, dtype=np.float64)
    if cams.ndim != 2 or cams.shape[1] != 3 or len(cams) == 0:
        raise ValueError(f"cameras_mm: expected shape (C, 3) with C >= 1, got {cams.shape}")
    cfg = UpperTrackConfig(voxel_mm=voxel_mm, max_points=n_points, seed=seed)
    with torch.no_grad():
        ss = surface_samples(forward_upper_body(trap.params, trap.sizes), density)
    pts_all = ss.points_mm.numpy()  # (F, M, 3)
    nrm_all = ss.normals.numpy()
    out = []
    for k, frame in enumerate(trap.frames):
        pts, nrm = pts_all[k], nrm_all[k]
        facing = (np.einsum("mj,cmj->cm", nrm, cams[:, None, :] - pts[None]) > 0.0).any(0)
        dense = pts[ss.exposed[k].numpy() & facing]
        thin = prepare_points(dense, cfg, frame)
        rng = np.random.default_rng([int(seed), int(frame)])
        out.append((frame, thin + noise_mm * rng.standard_normal(thin.shape)))
    return out


def _euler_yzx(R_world_thorax: np.ndarray) -> np.ndarray:
    """``(F, 3)`` (yaw, lean, side lean) in degrees with ``R = Rz(yaw) · R0 · Rz(−lean) ·
    Rx(side)`` (the scene files' thorax, :mod:`armtrack.tracker.synthetic.upper_scene`):
    ``R0ᵀ Rz(yaw) R0`` turns about thorax Y, so ``R0ᵀ R`` has intrinsic Y-Z-X angles
    ``(yaw, −lean, side)``."""
    from scipy.spatial.transform import Rotation

    e = Rotation.from_matrix(_R_WORLD_THORAX_0.T @ R_world_thorax).as_euler("YZX", degrees=True)
    return e * np.array([1.0, -1.0, 1.0])


def trap_scene_mapping(
    trap: TwistTrap | UpperBodyParams,
    *,
    sizes: UpperBodySizes | None = None,
    rig: str = "configs/rigs/default.yaml",
    name: str = "twist_trap",
    fields: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The same motion as an upper-body scene file's mapping, to render it as images.

    For :func:`armtrack.tracker.synthetic.upper_scene.upper_scene_from_mapping`; then
    :func:`~armtrack.tracker.synthetic.upper_scene.render_upper_scene` renders it (the blended
    soft body, not the tracker's primitives, with image noise, a background and a wandering
    light: an integration test of stereo and tracking together, seconds per frame). One
    keyframe per frame (linear easing), the shoulders as quaternions, so the scene's pose at
    every frame is the trap's. The rendered body takes the trap's shoulder offset (right; the
    left is its mirror), upper-arm and forearm lengths; its other sizes are the rendered
    body's defaults.

    Args:
        trap: a :class:`TwistTrap`, or parameters of batch ``(F,)``.
        sizes: the body of ``params`` (default :class:`UpperBodySizes`; a trap brings its own).
        rig: the rig file (``configs/rigs/tiny.yaml``: 160 × 120 images, for tests).
        name: the scene's name.
        fields: more :class:`~armtrack.tracker.synthetic.upper_scene.UpperSceneConfig` fields
            (``noise_sigma``, ``background``, …), replacing these.

    Returns:
        A plain, YAML-ready dict with ``kind: upper_body``.
    """
    from armtrack.config import config_to_dict
    from armtrack.tracker.synthetic.upper_body import UpperBodySizes as RenderedBody

    if isinstance(trap, TwistTrap):
        params, sizes, desc = trap.params, trap.sizes, trap.describe()
    elif isinstance(trap, UpperBodyParams):
        params, desc = trap, "upper-body motion from parameters"
        sizes = UpperBodySizes() if sizes is None else sizes
        if len(params.batch_shape) != 1:
            raise ValueError(
                f"trap: expected parameters of batch shape (F,), got {tuple(params.batch_shape)}"
            )
    else:
        raise TypeError(f"trap: expected a TwistTrap or UpperBodyParams, got {type(trap).__name__}")
    with torch.no_grad():
        pose = forward_upper_body(params, sizes)
    T = pose.T_world_thorax.numpy()
    angles = _euler_yzx(T[:, :3, :3])
    q = canonical_quaternion(params.shoulder_q.expand(*pose.batch_shape, 2, 4)).numpy()
    flex = np.degrees(params.elbow_rad.expand(*pose.batch_shape, 2).numpy())
    pron = np.degrees(params.pronation_rad.expand(*pose.batch_shape, 2).numpy())
    n = len(T)
    body = config_to_dict(RenderedBody())
    body["shoulder_offset_mm"] = [float(x) for x in sizes.right_shoulder_mm]
    body["upper_arm"]["length_mm"] = float(sizes.upper_arm_length_mm)
    body["forearm"]["length_mm"] = float(sizes.forearm_length_mm)

    def arm(i: int) -> dict[str, Any]:
        return {
            "easing": "linear",
            "keyframes": [
                {
                    "frame": k,
                    "quaternion": [float(x) for x in q[k, i]],
                    "elbow_flexion_deg": float(flex[k, i]),
                    "pronation_deg": float(pron[k, i]),
                }
                for k in range(n)
            ],
        }

    out: dict[str, Any] = {
        "kind": "upper_body",
        "name": name,
        "description": desc,
        "rig": rig,
        "n_frames": n,
        "body": body,
        "thorax": {
            "easing": "linear",
            "keyframes": [
                {
                    "frame": k,
                    "position_mm": [float(x) for x in T[k, :3, 3]],
                    "yaw_deg": float(angles[k, 0]),
                    "lean_deg": float(angles[k, 1]),
                    "side_lean_deg": float(angles[k, 2]),
                }
                for k in range(n)
            ],
        },
        "right_arm": arm(0),
        "left_arm": arm(1),
    }
    out.update(dict(fields or {}))
    return out
