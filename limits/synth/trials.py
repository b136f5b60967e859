"""Range-of-motion trials of a :class:`armtrack.limits.synth.subject.SyntheticSubject`, as lab markers.

What a lab records, in three parts (fractions of ``n_frames``):

* **circumduction, 20%** — the humerus swept all around (φ from −180° to 180°) at the elevation
  limit, ``θ = θ_max(φ) − m`` with a small margin ``m`` of 0.5–3° varying smoothly, twice round
  at each of six fixed twists (fractions 0.03, 0.2, 0.4, 0.6, 0.8 and 0.97 of the way from
  ``τ_lo`` to ``τ_hi``);
* **internal/external rotation sweeps, 20%** — at a grid of swings (θ in 0°, 20°, …, 160° where
  valid, planes every 30°), the twist swept smoothly from ``τ_lo + m`` to ``τ_hi − m`` and back;
* **free exploration, 60%** — the subject roams the whole range, pushing toward its limits: a
  chain of key poses, each a random valid pose 20–60° from the previous one (half of them drawn
  within 10° of the boundary), joined by slerp at about 3° per frame; a segment that leaves the
  valid set is rejected and another key pose drawn.

Elbow flexion varies smoothly in 30°–140°, except for short windows (about 2% of frames) of a
nearly straight elbow (5°–12°, so the twist is undefined and the fitter must drop them). About
0.3% of frames lose one marker (NaN).

Markers are in millimetres in a lab frame with Z up. In thorax coordinates (ISB: X forward,
Y up, Z right, origin IJ) they sit at ``IJ (0, 0, 0)``, ``C7 (−120, 0, 0)``, ``PX (10, −200, 0)``,
``T8 (−130, −200, 0)`` (so :func:`armtrack.limits.frames.thorax_frame` gives exactly the thorax axes),
``neck (−60, 60, 0)``, ``shoulder`` (glenohumeral centre) ``(−20, −40, 180)``;
``elbow = shoulder + L_upper · a1`` and ``wrist = elbow + L_fore · R (cos β, 0, −sin β)``
(the forearm convention of :mod:`armtrack.limits.frames`). The thorax stands in the lab turned 25° about
the vertical and sways gently (±3°, ±15 mm), so the ISB reference matters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from armtrack.limits.rotations import (
    canonical_quaternion,
    compose_swing_twist,
    geodesic_angle,
    quaternion_to_matrix,
    slerp,
)
from armtrack.limits.synth.subject import SyntheticSubject

__all__ = ["THORAX_MARKER_POSITIONS_MM", "Trials", "generate_trials"]

#: Marker positions in thorax coordinates (mm): ISB axes, origin IJ.
THORAX_MARKER_POSITIONS_MM = {
    "IJ": (0.0, 0.0, 0.0),
    "PX": (10.0, -200.0, 0.0),
    "C7": (-120.0, 0.0, 0.0),
    "T8": (-130.0, -200.0, 0.0),
    "neck": (-60.0, 60.0, 0.0),
    "shoulder": (-20.0, -40.0, 180.0),
}
UPPER_ARM_MM = 300.0
FOREARM_MM = 260.0
MARKER_ORDER = ("shoulder", "elbow", "wrist", "neck", "IJ", "PX", "C7", "T8")
PART_FRACTIONS = {"circumduction": 0.2, "rotation": 0.2, "free": 0.6}
PART_CODES = {"circumduction": 0, "rotation": 1, "free": 2}


@dataclass(frozen=True)
class Trials:
    """Synthetic ROM trials with their truth.

    Attributes:
        markers: name → ``(frames, 3)`` float64 lab positions in mm, with noise and NaN gaps.
        markers_clean: the same without noise and without gaps.
        frame_numbers: ``(frames,)`` int64, 1-based.
        rotations: ``(frames, 3, 3)`` float64, the true shoulder frame in the ISB thorax frame.
        quaternions: ``(frames, 4)`` float64 (w, x, y, z), canonical sign, the same rotations.
        elbow_flexion_deg: ``(frames,)`` float64, the true elbow flexion.
        part: ``(frames,)`` int8: 0 circumduction, 1 rotation sweep, 2 free motion.
        thorax_rotation: ``(frames, 3, 3)`` float64, the thorax axes in the lab (``R_lab_thorax``).
        thorax_origin_mm: ``(frames, 3)`` float64, IJ in the lab.
    """

    markers: dict[str, np.ndarray]
    markers_clean: dict[str, np.ndarray]
    frame_numbers: np.ndarray
    rotations: np.ndarray
    quaternions: np.ndarray
    elbow_flexion_deg: np.ndarray
    part: np.ndarray
    thorax_rotation: np.ndarray
    thorax_origin_mm: np.ndarray

    @property
    def n_frames(self) -> int:
        """The number of frames."""
        return len(self.frame_numbers)


def _smooth_noise(rng: np.random.Generator, n: int, periods: tuple[float, ...]) -> np.ndarray:
    """A smooth signal in [−1, 1]: a sum of sinusoids with random phases, ``(n,)``."""
    t = np.arange(n, dtype=np.float64)
    out = np.zeros(n)
    for p in periods:
        out += np.sin(2 * math.pi * t / p + rng.uniform(0, 2 * math.pi))
    return out / len(periods)


def _circumduction(subject: SyntheticSubject, n: int, rng: np.random.Generator) -> torch.Tensor:
    fractions = (0.03, 0.2, 0.4, 0.6, 0.8, 0.97)
    per = [n // len(fractions) + (i < n % len(fractions)) for i in range(len(fractions))]
    out = []
    for f, m in zip(fractions, per, strict=True):
        if m == 0:
            continue
        start = rng.uniform(-180, 180)
        ph = (start + np.linspace(0.0, 720.0, m, endpoint=False) + 180.0) % 360.0 - 180.0
        margin = 1.75 + 1.25 * _smooth_noise(rng, m, (157.0, 61.0))
        ph_t = torch.as_tensor(ph)
        th = subject.elevation_max_deg(ph_t) - torch.as_tensor(margin)
        lo, hi = subject.twist_limits_deg(th, ph_t)
        out.append(compose_swing_twist(th, ph_t, lo + f * (hi - lo)))
    return torch.cat(out) if out else torch.zeros(0, 4, dtype=torch.float64)


def _rotation_sweeps(subject: SyntheticSubject, n: int, rng: np.random.Generator) -> torch.Tensor:
    swings = [(0.0, 0.0)]
    for th in (20.0, 40.0, 60.0, 80.0, 100.0, 120.0, 140.0, 160.0):
        for ph in range(-180, 180, 30):
            if th <= float(subject.elevation_max_deg(torch.tensor(float(ph)))) - 3.0:
                swings.append((th, float(ph)))
    per = [n // len(swings) + (i < n % len(swings)) for i in range(len(swings))]
    out = []
    for (th, ph), m in zip(swings, per, strict=True):
        if m == 0:
            continue
        lo, hi = subject.twist_limits_deg(torch.tensor(th), torch.tensor(ph))
        margin = rng.uniform(0.5, 2.5)
        c, h = 0.5 * (lo + hi), 0.5 * (hi - lo) - margin
        t = np.linspace(0.0, 2.0 * math.pi * 2, m) + rng.uniform(0, 2 * math.pi)
        tw = c + h * torch.as_tensor(np.sin(t))
        out.append(compose_swing_twist(torch.full((m,), th), torch.full((m,), ph), tw))
    return torch.cat(out) if out else torch.zeros(0, 4, dtype=torch.float64)


def _free_motion(
    subject: SyntheticSubject, n: int, gen: torch.Generator, step_deg: float = 3.0
) -> torch.Tensor:
    out: list[torch.Tensor] = []
    have = 0
    pool = subject.sample_valid(max(4096, n), gen)
    margin = subject.boundary_distance_deg(pool)
    near_limit = pool[margin <= 10.0]
    current = pool[0]
    tries = 0
    while have < n:
        tries += 1
        src = near_limit if (tries % 2 == 0 and len(near_limit)) else pool
        cand = src[torch.randint(len(src), (64,), generator=gen)]
        ang = torch.rad2deg(geodesic_angle(current.expand_as(cand), cand))
        ok = torch.nonzero((ang >= 20.0) & (ang <= 60.0)).flatten()
        if ok.numel() == 0:
            continue
        target = cand[ok[0]]
        steps = max(2, math.ceil(float(ang[ok[0]]) / step_deg))
        t = torch.linspace(0.0, 1.0, steps + 1, dtype=torch.float64)[1:]
        seg = slerp(current.expand(steps, 4), target.expand(steps, 4), t)
        if not bool(subject.contains(seg).all()):
            continue
        out.append(seg)
        have += steps
        current = target
    return torch.cat(out)[:n]


def _thorax_pose(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``R_lab_thorax (n, 3, 3)`` and ``IJ`` in the lab ``(n, 3)`` mm: turned 25°, swaying gently."""
    base = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # thorax X→lab Y, Y→Z, Z→X
    sway = np.stack([3.0 * _smooth_noise(rng, n, (900.0, 370.0)) for _ in range(3)], axis=-1)
    sway[:, 2] += 25.0
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_rotvec(np.deg2rad(sway)).as_matrix() @ base
    origin = np.array([300.0, 500.0, 1350.0]) + np.stack(
        [15.0 * _smooth_noise(rng, n, (1100.0, 430.0)) for _ in range(3)], axis=-1
    )
    return rot, origin


def generate_trials(
    subject: SyntheticSubject, n_frames: int = 24000, noise_mm: float = 1.5, seed: int = 0
) -> Trials:
    """Generate range-of-motion trials (markers and truth) of a synthetic subject.

    Args:
        subject: the ground-truth shoulder.
        n_frames: the number of frames (split by :data:`PART_FRACTIONS`: 20% / 20% / 60%).
        noise_mm: standard deviation of the Gaussian noise added to every marker coordinate.
        seed: random seed; the same seed gives the same trials.

    Returns:
        :class:`Trials`.

    Raises:
        ValueError: ``n_frames`` < 10 or ``noise_mm`` negative.

    Example:
        >>> trials = generate_trials(SyntheticSubject(), n_frames=200, noise_mm=0.0)
        >>> trials.quaternions.shape, sorted(trials.markers)[:3]
        ((200, 4), ['C7', 'IJ', 'PX'])
    """
    if not isinstance(n_frames, int) or n_frames < 10:
        raise ValueError(f"n_frames: expected an integer >= 10, got {n_frames!r}")
    if not noise_mm >= 0.0:
        raise ValueError(f"noise_mm: expected a non-negative number, got {noise_mm!r}")
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(int(seed))
    n_c = round(PART_FRACTIONS["circumduction"] * n_frames)
    n_r = round(PART_FRACTIONS["rotation"] * n_frames)
    n_f = n_frames - n_c - n_r
    q = torch.cat(
        [
            _circumduction(subject, n_c, rng),
            _rotation_sweeps(subject, n_r, rng),
            _free_motion(subject, n_f, gen),
        ]
    )
    q = canonical_quaternion(q)
    part = np.repeat(np.array([0, 1, 2], dtype=np.int8), [n_c, n_r, n_f])
    rot = quaternion_to_matrix(q).numpy()

    # Elbow flexion: smooth in 30°–140°, with short nearly-straight windows (~2% of frames).
    flex = 85.0 + 55.0 * _smooth_noise(rng, n_frames, (211.0, 89.0, 37.0))
    flex = np.clip(flex, 30.0, 140.0)
    n_windows = max(1, round(0.02 * n_frames / 20))
    for s in rng.choice(max(1, n_frames - 20), size=n_windows, replace=False):
        flex[s : s + 20] = rng.uniform(5.0, 12.0)

    thx_rot, thx_org = _thorax_pose(n_frames, rng)
    beta = np.deg2rad(flex)
    fore_local = np.stack([np.cos(beta), np.zeros_like(beta), -np.sin(beta)], axis=-1)
    sh = np.asarray(THORAX_MARKER_POSITIONS_MM["shoulder"])
    elbow_t = sh + UPPER_ARM_MM * rot[:, :, 0]
    wrist_t = elbow_t + FOREARM_MM * np.einsum("nij,nj->ni", rot, fore_local)
    in_thorax = {
        name: np.broadcast_to(np.asarray(p), (n_frames, 3))
        for name, p in THORAX_MARKER_POSITIONS_MM.items()
    }
    in_thorax["elbow"], in_thorax["wrist"] = elbow_t, wrist_t
    clean = {
        name: np.einsum("nij,nj->ni", thx_rot, in_thorax[name]) + thx_org for name in MARKER_ORDER
    }
    noisy = {name: v + noise_mm * rng.standard_normal(v.shape) for name, v in clean.items()}
    n_gaps = max(1, round(0.003 * n_frames))
    for i in rng.choice(n_frames, size=n_gaps, replace=False):
        noisy[MARKER_ORDER[int(rng.integers(0, len(MARKER_ORDER)))]][i] = np.nan
    return Trials(
        markers=noisy,
        markers_clean=clean,
        frame_numbers=np.arange(1, n_frames + 1, dtype=np.int64),
        rotations=rot,
        quaternions=q.numpy(),
        elbow_flexion_deg=flex,
        part=part,
        thorax_rotation=thx_rot,
        thorax_origin_mm=thx_org,
    )
