# size: the suite is one catalogue — nine families, their shared motion checks and the expander.
"""A benchmark suite for shoulder priors: upper-body scenes of controlled difficulty.

Each family is a function ``family(**params, seed=0, name=None) -> mapping`` returning an
upper-body scene file's mapping (for
:func:`armtrack.tracker.synthetic.upper_scene.upper_scene_from_mapping`): the true motion as
:class:`armtrack.tracker.fitting.upper_kinematics.UpperBodyParams` of batch ``(F,)``, written
with one keyframe per frame by :func:`armtrack.testing.traps.trap_scene_mapping`, so the scene's
pose at every frame is exactly the one checked here. :func:`suite_scenes` expands a suite spec
(an experiment's ``generate.suite``) into named scenes and their tags.

Every true motion stays inside the default synthetic subject's range
(:class:`armtrack.limits.synth.SyntheticSubject`; both arms, in the right-arm convention), the
elbow in [0°, 150°], the pronation in [−90°, 90°] and the arms clear of the torso, so that a
correct learned prior never has to fight the truth; a family raises :class:`ValueError` when its
parameters would break that. World frame of the synthetic scenes (mm, Z up, the subject faces
+Y); ``configs/rigs/default.yaml`` (four cameras, 640 × 480) unless said; 20 frames/s; 30–36
frames.

=========== =========================================================================
family      what makes it hard — what a correct prior should do
=========== =========================================================================
trap        a straight arm twists by ``straight_twist_deg`` unseen (the forearm pronates back,
            the hand keeps its orientation), then bends: beyond 90° the half-turned arm with a
            backwards elbow explains the images — the prior must rule it out.
edge        a bent arm twists to ``inset_deg`` inside the edge of its twist range and slides
            along it — a prior tighter than the subject pulls a correct fit away (false
            corrections); a correct one leaves it alone.
ordinary    both arms wander through the subject's range (a smooth random walk between valid
            orientations, elbows 20–120°) — measures the prior's cost on ordinary motion.
occluded    the forearm passes ``behind`` the back (or ``front``: across the belly) as the
            cameras see it — the prior should keep the hidden arm plausible, not invent a twist.
fast        a trap played ``speedup`` times faster (large inter-frame motion) — the prior must
            hold where tracking from the last frame is a poor start.
two_cameras a trap seen by one stereo pair (``configs/rigs/two_cameras.yaml``) — thinner
            clouds, more ambiguity for the prior to resolve.
noisy       a trap with ``noise_sigma`` grey levels of sensor noise — noisier clouds.
sparse      a trap seen by the four cameras at 320 × 240 (``configs/rigs/low_res.yaml``) — a
            quarter of the pixels, clouds about a quarter as dense.
lost        a trap whose body leaves every camera's view for ``lost_frames`` frames mid-twist
            — the tracker re-initialises on a straight arm; the prior decides its twist.
=========== =========================================================================

Example:
    >>> spec = [{"family": "trap", "seeds": [0, 1], "params": {"straight_twist_deg": [60, 120]}}]
    >>> scenes = suite_scenes(spec)
    >>> [name for name, _, _ in scenes]
    ['trap_tw60_s0', 'trap_tw60_s1', 'trap_tw120_s0', 'trap_tw120_s1']
    >>> tags = scenes[3][2]
    >>> tags["family"], tags["straight_twist_deg"], tags["elevation_deg"], tags["cameras"]
    ('trap', 120, 60.0, 4)
"""

from __future__ import annotations

import inspect
import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

import numpy as np
import torch

from armtrack.limits.rotations import compose_swing_twist, geodesic_angle, slerp
from armtrack.limits.synth import SyntheticSubject
from armtrack.testing.traps import DEFAULT_IJ_MM, trap_scene_mapping, twist_trap
from armtrack.tracker.fitting.upper_body import UpperBodySizes
from armtrack.tracker.fitting.upper_kinematics import SIDES, UpperBodyParams, forward_upper_body
from armtrack.tracker.synthetic.scene import R_WORLD_THORAX_0

__all__ = [
    "FAMILIES",
    "LOW_RES_RIG",
    "TAG_KEYS",
    "TWO_CAMERA_RIG",
    "body_out_of_view",
    "check_motion",
    "edge",
    "fast",
    "lost",
    "noisy",
    "occluded",
    "ordinary",
    "sparse",
    "suite_scenes",
    "trap",
    "two_cameras",
]

Side = Literal["right", "left"]
FPS = 20.0
DEFAULT_RIG = "configs/rigs/default.yaml"
#: One stereo pair: ``cam0``/``cam1`` of the default rig.
TWO_CAMERA_RIG = "configs/rigs/two_cameras.yaml"
#: The default rig's four cameras at 320 × 240.
LOW_RES_RIG = "configs/rigs/low_res.yaml"
#: Frames of a trap's lead-in (the elbow straightens from ``flex_to_deg``, the twist visible).
LEAD_IN_FRAMES = 8
#: Straight plus bending frames of a trap at normal speed (half each).
TRAP_FRAMES = 28
#: Columns of every scene's tags, in order (``None`` where a family has no such parameter).
TAG_KEYS = (
    "family", "seed", "side", "straight_twist_deg", "elevation_deg", "plane_deg", "inset_deg",
    "edge", "occlusion", "speedup", "lost_frames", "cameras", "noise_sigma", "fps", "n_frames",
)  # fmt: skip
_TAG_DEFAULTS: dict[str, Any] = {"occlusion": "none", "speedup": 1, "lost_frames": 0}
#: Short codes of the parameters in scene names (``""``: the value alone).
_CODES = {
    "straight_twist_deg": "tw", "elevation_deg": "el", "plane_deg": "pl", "side": "",
    "inset_deg": "in", "edge": "", "occlusion": "", "speedup": "x", "noise_sigma": "n",
    "lost_frames": "lost",
}  # fmt: skip
#: The torso ellipsoid of :class:`UpperBodySizes` (thorax frame, mm) grown by a limb's radius.
_TORSO_CENTRE = np.array([-50.0, -230.0, 0.0])
_TORSO_SEMI = np.array([105.0, 270.0, 150.0]) + 40.0


# ---- the true motion: parameters and their checks ----------------------------------------------
def _eased(n: int) -> torch.Tensor:
    """``(n,)`` smoothstep from 0 to 1 (both ends included; ``n ≥ 2``)."""
    u = torch.linspace(0.0, 1.0, n, dtype=torch.float64)
    return u * u * (3.0 - 2.0 * u)


def _thorax(n: int, seed: int, sway_deg: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """``(rotvec (n, 3) rad, IJ (n, 3) mm)``: facing the cameras turned by ±15°, IJ moved by
    ±80 mm (as the kit's traps), plus a slow sway of yaw, lean and side lean by ``sway_deg``."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng([int(seed), 0x7E0])
    yaw0 = rng.uniform(-15.0, 15.0)
    ij = np.asarray(DEFAULT_IJ_MM) + np.array([*rng.uniform(-80.0, 80.0, 2), 0.0])
    t = 2.0 * np.pi * np.arange(n) / max(n, 1)
    ph = rng.uniform(0.0, 2.0 * np.pi, 3)
    yaw = yaw0 + sway_deg * np.sin(t + ph[0])
    lean, side = 0.7 * sway_deg * np.sin(t + ph[1]), 0.5 * sway_deg * np.sin(t + ph[2])
    R = (
        Rotation.from_euler("z", yaw[:, None], degrees=True).as_matrix()
        @ R_WORLD_THORAX_0
        @ Rotation.from_euler("z", -lean[:, None], degrees=True).as_matrix()
        @ Rotation.from_euler("x", side[:, None], degrees=True).as_matrix()
    )
    rotvec = torch.as_tensor(Rotation.from_matrix(R).as_rotvec())
    return rotvec, torch.as_tensor(ij).expand(n, 3).clone()


def _control_arm(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The other arm: hanging a little forward, bent, still: ``(q (n, 4), flex, pron (n,) deg)``."""
    rng = np.random.default_rng([int(seed), 0xC7])
    c = rng.uniform([5.0, 40.0, -10.0, 45.0, -10.0], [20.0, 90.0, 10.0, 80.0, 20.0])
    q = compose_swing_twist(*(torch.tensor(v, dtype=torch.float64) for v in c[:3]))
    return q.expand(n, 4).clone(), torch.full((n,), c[3]), torch.full((n,), c[4])


def _params(
    rotvec: torch.Tensor, ij: torch.Tensor, arms: Mapping[str, tuple[torch.Tensor, ...]]
) -> UpperBodyParams:
    """Parameters ``(F,)`` from the thorax and each side's ``(q (F, 4), flex, pron (F,) deg)``."""
    q, flex, pron = (torch.stack([arms[s][k] for s in SIDES], 1) for k in range(3))
    return UpperBodyParams(rotvec, ij, q, torch.deg2rad(flex), torch.deg2rad(pron))


def _take(p: UpperBodyParams, index: Sequence[int]) -> UpperBodyParams:
    """The frames ``index`` of parameters ``(F,)`` (repeats allowed)."""
    i = torch.as_tensor(list(index))
    return UpperBodyParams(
        p.thorax_rotvec[i], p.thorax_translation_mm[i], p.shoulder_q[i], p.elbow_rad[i],
        p.pronation_rad[i],
    )  # fmt: skip


def _violations(p: UpperBodyParams, min_margin_deg: float) -> torch.Tensor:
    """``(F, 2)`` bool: the arm leaves the subject (or comes within ``min_margin_deg`` of its
    edge), the elbow or pronation range, or a point of it enters the (grown) torso."""
    subject = SyntheticSubject()
    q = p.shoulder_q
    bad = ~subject.contains(q) | (subject.margin_deg(q) < min_margin_deg)
    flex, pron = torch.rad2deg(p.elbow_rad), torch.rad2deg(p.pronation_rad)
    bad |= (flex < -1e-9) | (flex > 150.0) | (pron.abs() > 90.0)
    with torch.no_grad():
        pose = forward_upper_body(p, UpperBodySizes())
    T = pose.T_world_thorax.numpy()
    joints = [pose.elbow_mm, pose.wrist_mm, pose.hand_mm, 0.5 * (pose.elbow_mm + pose.wrist_mm)]
    for w in joints:  # (F, 2, 3) world → thorax frame (the upper arm may rest on the torso)
        local = np.einsum("fji,fsj->fsi", T[:, :3, :3], w.numpy() - T[:, None, :3, 3])
        inside = (((local - _TORSO_CENTRE) / _TORSO_SEMI) ** 2).sum(-1) < 1.0
        bad |= torch.as_tensor(inside)
    return bad


def check_motion(p: UpperBodyParams, what: str, min_margin_deg: float = 0.5) -> None:
    """Refuse a true motion ``(F,)`` that a correct prior would have to fight (module docstring).

    Raises:
        ValueError: naming the frames and arms, and what to change.
    """
    bad = _violations(p, min_margin_deg)
    if bool(bad.any()):
        where = {SIDES[s]: torch.nonzero(bad[:, s])[:, 0].tolist() for s in range(2)}
        raise ValueError(
            f"{what}: the true motion leaves the default subject's range (or its elbow and "
            f"pronation ranges, or enters the torso) on frames {where}; choose a smaller twist, "
            "another swing or another seed"
        )


def _mapping(p: UpperBodyParams, name: str, desc: str, **fields: Any) -> dict[str, Any]:
    fields = {"fps": FPS, "description": desc, **fields}
    fields.setdefault("lighting", {"seed": int(fields.get("seed", 0))})
    return trap_scene_mapping(p, rig=fields.pop("rig", DEFAULT_RIG), name=name, fields=fields)


# ---- the families ---------------------------------------------------------------------------
def _trap(
    straight_twist_deg: float,
    elevation_deg: float,
    plane_deg: float,
    side: Side,
    seed: int,
    lead_in: int = LEAD_IN_FRAMES,
    frames: int = TRAP_FRAMES,
    flex_to_deg: float = 90.0,
) -> UpperBodyParams:
    """The kit's twist trap (:func:`armtrack.testing.traps.twist_trap`) after a lead-in: the
    elbow straightens from ``flex_to_deg`` at the start twist (seen), ``lead_in`` frames."""
    t = twist_trap(
        elevation_deg, plane_deg, straight_twist_deg, flex_to_deg, side, frames=frames, seed=seed
    )
    p = _take(t.params, [0] * lead_in + list(range(t.n_frames)))
    elbow = p.elbow_rad.clone()
    s = (1.0 - _eased(lead_in + 1)[:-1]) if lead_in else torch.zeros(0, dtype=torch.float64)
    elbow[:lead_in, t.side_index] = math.radians(flex_to_deg) * s
    return UpperBodyParams(
        p.thorax_rotvec, p.thorax_translation_mm, p.shoulder_q, elbow, p.pronation_rad
    )


def _trap_scene(
    family: str,
    desc: str,
    trap_args: tuple[float, float, float, Side, int],
    name: str | None,
    **fields: Any,
) -> dict[str, Any]:
    """The scene mapping of a family that is the plain trap (``trap_args``: :func:`_trap`'s
    twist, elevation, plane, side and seed) seen or rendered another way (``fields``)."""
    p = _trap(*trap_args)
    check_motion(p, family)
    return _mapping(p, name or family, desc, seed=trap_args[4], **fields)


def trap(
    straight_twist_deg: float = 120.0,
    elevation_deg: float = 60.0,
    plane_deg: float = 45.0,
    side: Side = "right",
    *,
    seed: int = 0,
    name: str | None = None,
) -> dict[str, Any]:
    """The twist trap (8-frame lead-in, 14 straight frames twisting by ``straight_twist_deg``
    with the hand's orientation kept, 14 bending to 90°): 36 frames.

    The twist is centred in the subject's range at the swing ``(elevation_deg, plane_deg)``;
    at most about 145° fit (2 × the half-width − 10°).
    """
    desc = f"Twist trap: {side} arm straight, twists by {straight_twist_deg:g} deg unseen, bends."
    args = (straight_twist_deg, elevation_deg, plane_deg, side, seed)
    return _trap_scene("trap", desc, args, name)


def edge(
    elevation_deg: float = 60.0,
    plane_deg: float = 45.0,
    inset_deg: float = 4.0,
    edge: Literal["external", "internal"] = "external",
    side: Side = "right",
    *,
    seed: int = 0,
    name: str | None = None,
    n_frames: int = 36,
) -> dict[str, Any]:
    """A bent arm (elbow 75–105°) twists from the middle of its range to ``inset_deg`` inside
    its ``external`` (or ``internal``) twist limit in 8 frames, then swings ±8° in elevation and
    ±10° in plane with the twist ``inset_deg`` inside the limit all along."""
    if edge not in ("external", "internal"):
        raise ValueError(f"edge: expected 'external' or 'internal', got {edge!r}")
    if n_frames < 12:
        raise ValueError(f"n_frames: expected at least 12, got {n_frames!r}")
    if not 0.5 <= inset_deg <= 30.0:
        raise ValueError(f"inset_deg: expected degrees in [0.5, 30], got {inset_deg!r}")
    subject = SyntheticSubject()
    k = torch.arange(n_frames, dtype=torch.float64)
    approach = torch.cat([_eased(8), torch.ones(n_frames - 8, dtype=torch.float64)])
    w = torch.clamp(k - 7, min=0.0) * (2.0 * math.pi / (n_frames - 8))
    el = elevation_deg + 8.0 * torch.sin(w)
    pl = plane_deg + 10.0 * torch.sin(0.5 * w)
    lo, hi = subject.twist_limits_deg(el, pl)
    target = hi - inset_deg if edge == "external" else lo + inset_deg
    tw = 0.5 * (lo + hi) + approach * (target - 0.5 * (lo + hi))
    flex = 90.0 + 15.0 * torch.sin(0.7 * w)
    pron = 20.0 * torch.sin(0.5 * w)
    rotvec, ij = _thorax(n_frames, seed)
    arms = {side: (compose_swing_twist(el, pl, tw), flex, pron)}
    arms[SIDES[1 - SIDES.index(side)]] = _control_arm(n_frames, seed)
    p = _params(rotvec, ij, arms)
    check_motion(p, "edge", min_margin_deg=min(inset_deg, 1.0) - 0.01)
    desc = f"Edge: {side} arm bent, twisted {inset_deg:g} deg inside its {edge} limit."
    return _mapping(p, name or "edge", desc, seed=seed)


def _walk(
    pool: torch.Tensor, n: int, rng: np.random.Generator, legs: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A smooth walk ``(q (n, 4), flex, pron (n,) deg)`` through ``legs + 1`` waypoints of
    ``pool``, each 25–75° from the last; at each, the elbow 20–120° and the pronation ±60°."""
    idx = [int(rng.integers(len(pool)))]
    for _ in range(legs):
        d = torch.rad2deg(geodesic_angle(pool[idx[-1]], pool))
        near = torch.nonzero((d > 25.0) & (d < 75.0))[:, 0]
        near = near if len(near) else torch.arange(len(pool))
        idx.append(int(near[rng.integers(len(near))]))
    way = pool[idx]
    ends = np.linspace(0, n - 1, legs + 1).round().astype(int)
    seg = np.clip(np.searchsorted(ends, np.arange(n), side="right") - 1, 0, legs - 1)
    u = torch.as_tensor((np.arange(n) - ends[seg]) / (ends[seg + 1] - ends[seg]))
    s = u * u * (3.0 - 2.0 * u)
    q = slerp(way[seg], way[seg + 1], s)
    flex_w = torch.as_tensor(rng.uniform(20.0, 120.0, legs + 1))
    pron_w = torch.as_tensor(rng.uniform(-60.0, 60.0, legs + 1))
    lerp = lambda v: v[seg] + s * (v[seg + 1] - v[seg])  # noqa: E731
    return q, lerp(flex_w), lerp(pron_w)


def ordinary(*, seed: int = 0, name: str | None = None, n_frames: int = 36) -> dict[str, Any]:
    """Both arms walk smoothly through 5 waypoints drawn uniformly from the subject's valid set
    (:meth:`SyntheticSubject.sample_valid`, at least 10° inside its edge, elevation ≤ 120°);
    paths that leave the set or enter the torso are drawn again. The trunk sways by ±4°."""
    subject = SyntheticSubject()
    gen = torch.Generator().manual_seed(int(seed))
    pool = subject.sample_valid(3000, generator=gen)
    el = subject.swing_twist_deg(pool)[0]
    pool = pool[(subject.margin_deg(pool) >= 10.0) & (el <= 120.0)]
    rng = np.random.default_rng([int(seed), 0x0D])
    rotvec, ij = _thorax(n_frames, seed, sway_deg=4.0)
    arms: dict[str, tuple[torch.Tensor, ...]] = {}
    for side in SIDES:  # an arm's checks do not depend on the other arm (the torso is symmetric)
        for _ in range(200):
            arms[side] = _walk(pool, n_frames, rng, legs=4)
            if not bool(
                _violations(_params(rotvec, ij, dict.fromkeys(SIDES, arms[side])), 3.0).any()
            ):
                break
        else:
            raise ValueError(
                f"ordinary: no valid walk of the {side} arm in 200 draws (seed {seed})"
            )
    p = _params(rotvec, ij, arms)
    check_motion(p, "ordinary", min_margin_deg=3.0)
    return _mapping(p, name or "ordinary", "Ordinary: both arms wander in their range.", seed=seed)


#: The occluded poses (elevation, plane, twist, elbow, pronation; degrees) and the visible start.
_OCCLUDED_POSES = {
    "behind": (50.0, -100.0, -52.0, 70.0, 30.0),  # the forearm across the lower back
    "front": (25.0, 90.0, -50.0, 100.0, 0.0),  # the forearm across the belly
}
_VISIBLE_POSE = (25.0, 20.0, 0.0, 70.0, 0.0)


def occluded(
    occlusion: Literal["behind", "front"] = "behind",
    side: Side = "right",
    *,
    seed: int = 0,
    name: str | None = None,
    n_frames: int = 36,
) -> dict[str, Any]:
    """The arm moves from beside the body (frames 0–9) to the forearm ``behind`` the lower back
    (or in ``front`` of the belly), stays there moving a little (twist ±8°, elbow ±12°) for
    16 frames, and comes back; the other arm hangs still."""
    if occlusion not in _OCCLUDED_POSES:
        raise ValueError(f"occlusion: expected one of {sorted(_OCCLUDED_POSES)}, got {occlusion!r}")
    a, b = torch.tensor(_VISIBLE_POSE), torch.tensor(_OCCLUDED_POSES[occlusion])
    hold = n_frames - 20
    u = torch.cat([_eased(10), torch.ones(hold, dtype=torch.float64), _eased(10).flip(0)])
    x = a + u[:, None] * (b - a)  # (n, 5)
    w = torch.zeros(n_frames, dtype=torch.float64)
    w[10 : 10 + hold] = torch.linspace(0.0, 2.0 * math.pi, hold, dtype=torch.float64)
    x[:, 2] += 8.0 * torch.sin(w)
    x[:, 3] += 12.0 * torch.sin(0.5 * w)
    rotvec, ij = _thorax(n_frames, seed)
    arms = {side: (compose_swing_twist(x[:, 0], x[:, 1], x[:, 2]), x[:, 3], x[:, 4])}
    arms[SIDES[1 - SIDES.index(side)]] = _control_arm(n_frames, seed)
    p = _params(rotvec, ij, arms)
    check_motion(p, "occluded", min_margin_deg=3.0)
    desc = f"Occluded: the {side} forearm passes {occlusion} the torso and back."
    return _mapping(p, name or "occluded", desc, seed=seed)


def fast(
    speedup: float = 3.0,
    straight_twist_deg: float = 120.0,
    elevation_deg: float = 60.0,
    plane_deg: float = 45.0,
    side: Side = "right",
    *,
    seed: int = 0,
    name: str | None = None,
    n_frames: int = 30,
) -> dict[str, Any]:
    """The trap with its lead-in, twist and bend each in ``1/speedup`` of the frames (at least
    2), held still before (the bent arm, seen) and for 6 frames after: ``n_frames`` in all."""
    if not 1.5 <= speedup <= 7.0:
        raise ValueError(f"speedup: expected a factor in [1.5, 7], got {speedup!r}")
    lead = max(2, round(LEAD_IN_FRAMES / speedup))
    frames = max(4, round(TRAP_FRAMES / speedup))
    pre = n_frames - 6 - lead - frames
    if pre < 0:
        raise ValueError(f"n_frames: expected at least {n_frames - pre} at speedup {speedup:g}")
    p = _trap(straight_twist_deg, elevation_deg, plane_deg, side, seed, lead, frames)
    p = _take(p, [0] * pre + list(range(lead + frames)) + [lead + frames - 1] * 6)
    check_motion(p, "fast")
    desc = f"Fast trap: {straight_twist_deg:g} deg of twist in {frames // 2} frames."
    return _mapping(p, name or "fast", desc, seed=seed)


def two_cameras(
    straight_twist_deg: float = 120.0,
    elevation_deg: float = 60.0,
    plane_deg: float = 45.0,
    side: Side = "right",
    *,
    seed: int = 0,
    name: str | None = None,
) -> dict[str, Any]:
    """The trap (:func:`trap`) seen by one stereo pair (:data:`TWO_CAMERA_RIG`)."""
    desc = "Twist trap seen by two cameras (one stereo pair)."
    args = (straight_twist_deg, elevation_deg, plane_deg, side, seed)
    return _trap_scene("two_cameras", desc, args, name, rig=TWO_CAMERA_RIG)


def sparse(
    straight_twist_deg: float = 120.0,
    elevation_deg: float = 60.0,
    plane_deg: float = 45.0,
    side: Side = "right",
    *,
    seed: int = 0,
    name: str | None = None,
) -> dict[str, Any]:
    """The trap (:func:`trap`) seen by the four cameras at half the resolution
    (:data:`LOW_RES_RIG`): sparser clouds."""
    desc = "Twist trap seen by four cameras at 320 x 240 (sparse clouds)."
    args = (straight_twist_deg, elevation_deg, plane_deg, side, seed)
    return _trap_scene("sparse", desc, args, name, rig=LOW_RES_RIG)


def noisy(
    noise_sigma: float = 6.0,
    straight_twist_deg: float = 120.0,
    elevation_deg: float = 60.0,
    plane_deg: float = 45.0,
    side: Side = "right",
    *,
    seed: int = 0,
    name: str | None = None,
) -> dict[str, Any]:
    """The trap (:func:`trap`) with ``noise_sigma`` grey levels of sensor noise (default 1)."""
    if not 0.0 <= noise_sigma <= 40.0:
        raise ValueError(f"noise_sigma: expected grey levels in [0, 40], got {noise_sigma!r}")
    desc = f"Twist trap with sensor noise of {noise_sigma:g} grey levels."
    args = (straight_twist_deg, elevation_deg, plane_deg, side, seed)
    return _trap_scene("noisy", desc, args, name, noise_sigma=float(noise_sigma))


#: Where the body goes while lost (world mm, added to IJ): 3.5 m to the subject's right.
LOST_OFFSET_MM = (3500.0, 0.0, 0.0)


def lost(
    lost_frames: int = 4,
    straight_twist_deg: float = 120.0,
    elevation_deg: float = 60.0,
    plane_deg: float = 45.0,
    side: Side = "right",
    *,
    seed: int = 0,
    name: str | None = None,
) -> dict[str, Any]:
    """The trap (:func:`trap`) with the whole body moved out of every camera's view
    (:data:`LOST_OFFSET_MM`) for ``lost_frames`` frames in the middle of the straight twist: it
    comes back straight and twisted, to be found again."""
    if int(lost_frames) != lost_frames or not 1 <= lost_frames <= 10:
        raise ValueError(f"lost_frames: expected an integer in [1, 10], got {lost_frames!r}")
    p = _trap(straight_twist_deg, elevation_deg, plane_deg, side, seed)
    start = LEAD_IN_FRAMES + TRAP_FRAMES // 4 - int(lost_frames) // 2
    ij = p.thorax_translation_mm.clone()
    ij[start : start + int(lost_frames)] += torch.tensor(LOST_OFFSET_MM, dtype=torch.float64)
    p = UpperBodyParams(p.thorax_rotvec, ij, p.shoulder_q, p.elbow_rad, p.pronation_rad)
    check_motion(p, "lost")
    desc = f"Twist trap; the body leaves the view for {lost_frames} frames mid-twist."
    return _mapping(p, name or "lost", desc, seed=seed)


#: Family name → its function.
FAMILIES: dict[str, Callable[..., dict[str, Any]]] = {
    f.__name__: f for f in (trap, edge, ordinary, occluded, fast, two_cameras, sparse, noisy, lost)
}


# ---- checks on a scene, and the suite -------------------------------------------------------
def body_out_of_view(scene: Any, margin_mm: float = 150.0) -> np.ndarray:
    """``(F,)`` bool: whether the body is outside every camera's view at each frame.

    The body is bounded by a sphere around its joints (IJ, head, abdomen, both arms' joints and
    thumbs) grown by ``margin_mm``; a camera cannot see it when the sphere lies behind the
    camera or beyond one of its frustum's side planes (pinhole, widened by 10% for the lens).

    Args:
        scene: an :class:`armtrack.tracker.synthetic.upper_scene.UpperScene`.
        margin_mm: added to the radius (the surface around the joints), mm.
    """
    from armtrack.tracker.synthetic.upper_body import forward_kinematics

    j = forward_kinematics(scene.pose(), scene.body)
    T = j.T_world_thorax
    local = np.array([[-5.0, 330.0, 0.0], [-55.0, -610.0, 0.0], [0.0, 0.0, 0.0]])
    pts = [np.einsum("fij,pj->fpi", T[:, :3, :3], local) + T[:, None, :3, 3]]
    for a in (j.right, j.left):
        for k in ("shoulder_mm", "elbow_mm", "wrist_mm", "hand_mm", "thumb_tip_mm"):
            pts.append(getattr(a, k)[:, None])
    pts_all = np.concatenate(pts, axis=1)  # (F, P, 3)
    centre = pts_all.mean(1)
    radius = np.linalg.norm(pts_all - centre[:, None], axis=-1).max(1) + margin_mm
    out = np.ones(len(centre), dtype=bool)
    for cam in scene.rig.cameras:
        c = centre @ cam.T_cam_world[:3, :3].T + cam.T_cam_world[:3, 3]
        K = cam.K
        seen = c[:, 2] > -radius
        edges = ((0, -K[0, 2], cam.width - 1 - K[0, 2]), (1, -K[1, 2], cam.height - 1 - K[1, 2]))
        for axis, lo, hi in edges:
            f = K[axis, axis]
            for slope, sign in ((1.1 * hi / f, 1.0), (1.1 * lo / f, -1.0)):
                n = np.zeros(3)
                n[axis], n[2] = sign, -sign * slope
                seen &= c @ (n / np.linalg.norm(n)) < radius
        out &= ~seen
    return out


def _fmt(v: Any) -> str:
    return f"{v:g}" if isinstance(v, int | float) and not isinstance(v, bool) else str(v)


def _tags(family: str, kw: Mapping[str, Any], mapping: Mapping[str, Any]) -> dict[str, Any]:
    from armtrack.resources import resolve_path
    from armtrack.tracker.sensing.cameras import load_rig

    sig = inspect.signature(FAMILIES[family]).parameters
    values = {k: p.default for k, p in sig.items() if k not in ("name", "n_frames")}
    values.update(kw)
    rig = load_rig(resolve_path(mapping["rig"], f"{family}: rig"))
    derived = {
        "family": family,
        "side": values.get("side", "both"),
        "cameras": len(rig.cameras),
        "noise_sigma": mapping.get("noise_sigma", 1.0),
        "fps": mapping["fps"],
        "n_frames": mapping["n_frames"],
    }
    return {k: derived.get(k, values.get(k, _TAG_DEFAULTS.get(k))) for k in TAG_KEYS}


def suite_scenes(
    spec: Sequence[Mapping[str, Any]],
) -> list[tuple[str, dict[str, Any], dict[str, Any]]]:
    """Expand a suite spec into ``(name, scene mapping, tags)`` per scene.

    Each entry of ``spec`` is ``{family: NAME, seeds: [0, …], params: {KEY: [values…]}, name:
    PREFIX}`` (``seeds`` default ``[0]``; a scalar value is one value; ``name`` default the
    family): the grid over the listed values × the seeds, in that order, the parameters in the
    family's signature order. A scene's name is the prefix, each listed parameter's code and
    value, and the seed (``trap_tw120_el60_s1``): the same spec gives the same names, mappings
    and tags. The tags (:data:`TAG_KEYS`) are the family's parameters with its defaults filled
    in, the rig's camera count, the noise, the frame rate and the frame count.

    Raises:
        ValueError: an unknown family or parameter, an empty value list, a bad seed, or a
            motion its family refuses; the message names the entry.
    """
    out = []
    for i, entry in enumerate(spec):
        where = f"suite[{i}]"
        extra = sorted(set(entry) - {"family", "seeds", "params", "name"})
        if extra:
            raise ValueError(f"{where}: unknown keys {extra}; expected family, seeds, params, name")
        family = entry.get("family")
        if family not in FAMILIES:
            raise ValueError(f"{where}.family: expected one of {sorted(FAMILIES)}, got {family!r}")
        sig = [k for k in inspect.signature(FAMILIES[family]).parameters if k in _CODES]
        params = dict(entry.get("params") or {})
        unknown = sorted(set(params) - set(sig))
        if unknown:
            raise ValueError(f"{where}.params: {family} has no {unknown}; it takes {sig}")
        grid = {
            k: params[k] if isinstance(params[k], list) else [params[k]] for k in sig if k in params
        }
        if any(not v for v in grid.values()):
            raise ValueError(f"{where}.params: every parameter needs at least one value")
        seeds = entry.get("seeds", [0])
        if not isinstance(seeds, list) or not seeds or not all(type(s) is int for s in seeds):
            raise ValueError(f"{where}.seeds: expected a non-empty list of integers, got {seeds!r}")
        prefix = entry.get("name") or family
        for combo in itertools.product(*grid.values()):
            kw = dict(zip(grid, combo, strict=True))
            for seed in seeds:
                parts = [prefix, *(f"{_CODES[k]}{_fmt(v)}" for k, v in kw.items()), f"s{seed}"]
                name = "_".join(parts)
                try:
                    mapping = FAMILIES[family](**kw, seed=seed, name=name)
                except (TypeError, ValueError) as err:
                    raise ValueError(f"{where} ({name}): {err}") from None
                out.append((name, mapping, {**_tags(family, kw, mapping), "seed": seed}))
    return out
