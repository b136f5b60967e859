"""Labelled test poses of a synthetic subject, and a subject's files on disk.

Test-pose sets (:func:`generate_test_poses`):

* ``uniform`` — uniform over SO(3) (Haar), labelled by the truth;
* ``band`` — uniform within ``band_deg`` (20°) of the boundary, by the true geodesic distance,
  half inside and half outside;
* ``inverted`` — valid poses turned 180° about the humerus (``R · Rx(π)``): all invalid, since
  every twist interval is narrower than 180°;
* ``valid`` — uniform over the valid set.

Files written by :func:`write_synthetic_subject` (see the README it writes beside them):
``subject.yaml``, ``trials.csv``, ``trials_truth.npz``, ``test_poses.npz``, ``README.txt``.
"""

from __future__ import annotations

import io
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from armtrack.config import load_config, save_config
from armtrack.fileio import atomic_write
from armtrack.limits.rotations import canonical_quaternion, quaternion_multiply, random_quaternion
from armtrack.limits.synth.subject import SubjectROM, SyntheticSubject
from armtrack.limits.synth.trials import MARKER_ORDER, PART_FRACTIONS, generate_trials

__all__ = [
    "SET_NAMES",
    "SyntheticSubjectFiles",
    "TestPoses",
    "generate_test_poses",
    "load_synthetic_subject",
    "write_synthetic_subject",
]

SET_NAMES = ("uniform", "band", "inverted", "valid")


@dataclass(frozen=True)
class TestPoses:
    """Labelled test orientations.

    Attributes:
        quaternions: ``(n, 4)`` float64 (w, x, y, z), canonical sign.
        label: ``(n,)`` bool, valid under the truth.
        set_name: ``(n,)`` numpy str array, one of :data:`SET_NAMES`.
        signed_distance_deg: ``(n,)`` float64 true signed geodesic distance to the boundary
            (> 0 inside), NaN for the ``uniform`` set (not computed there).
    """

    __test__ = False  # not a pytest test class

    quaternions: torch.Tensor
    label: torch.Tensor
    set_name: np.ndarray
    signed_distance_deg: torch.Tensor

    def subset(self, name: str) -> TestPoses:
        """The poses of one set."""
        if name not in SET_NAMES:
            raise ValueError(f"name: expected one of {', '.join(SET_NAMES)}, got {name!r}")
        m = self.set_name == name
        mt = torch.as_tensor(m)
        return TestPoses(
            self.quaternions[mt], self.label[mt], self.set_name[m], self.signed_distance_deg[mt]
        )

    def __len__(self) -> int:
        return len(self.label)


def _band(
    subject: SyntheticSubject, n: int, band_deg: float, gen: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    n_in, n_out = n // 2, n - n // 2
    ins, outs, d_in, d_out = [], [], [], []
    have_in = have_out = 0
    while have_in < n_in or have_out < n_out:
        if have_in < n_in:
            cand = subject.sample_valid(max(256, 2 * (n_in - have_in)), gen)
            d = subject.boundary_distance_deg(cand)
            keep = d <= band_deg
            ins.append(cand[keep])
            d_in.append(d[keep])
            have_in += int(keep.sum())
        if have_out < n_out:
            cand = random_quaternion(
                max(512, 3 * (n_out - have_out)), generator=gen, dtype=torch.float64
            )
            cand = cand[~subject.contains(cand)]
            d = subject.boundary_distance_deg(cand)
            keep = d >= -band_deg
            outs.append(cand[keep])
            d_out.append(d[keep])
            have_out += int(keep.sum())
    q = torch.cat([torch.cat(ins)[:n_in], torch.cat(outs)[:n_out]])
    d = torch.cat([torch.cat(d_in)[:n_in], torch.cat(d_out)[:n_out]])
    return q, d


def generate_test_poses(
    subject: SyntheticSubject,
    seed: int = 0,
    *,
    n_uniform: int = 200_000,
    n_band: int = 20_000,
    n_inverted: int = 10_000,
    n_valid: int = 20_000,
    band_deg: float = 20.0,
) -> TestPoses:
    """Labelled test poses: the ``uniform``, ``band``, ``inverted`` and ``valid`` sets, in that order.

    Args:
        subject: the ground truth.
        seed: random seed (the same seed gives the same poses).
        n_uniform, n_band, n_inverted, n_valid: the size of each set.
        band_deg: half-width of the band around the boundary (degrees, geodesic).

    Returns:
        :class:`TestPoses`.

    Example:
        >>> p = generate_test_poses(SyntheticSubject(), n_uniform=100, n_band=10, n_inverted=10, n_valid=10)
        >>> len(p), bool(p.subset("inverted").label.any()), bool(p.subset("valid").label.all())
        (130, False, True)
    """
    for k, v in {
        "n_uniform": n_uniform,
        "n_band": n_band,
        "n_inverted": n_inverted,
        "n_valid": n_valid,
    }.items():
        if not isinstance(v, int) or v < 0:
            raise ValueError(f"{k}: expected a non-negative integer, got {v!r}")
    if not 0.0 < band_deg <= 90.0:
        raise ValueError(f"band_deg: expected a value in (0, 90], got {band_deg!r}")
    gen = torch.Generator().manual_seed(int(seed))
    uni = random_quaternion(n_uniform, generator=gen, dtype=torch.float64)
    band, band_d = _band(subject, n_band, band_deg, gen)
    base = subject.sample_valid(n_inverted, gen)
    flip = torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=torch.float64).expand_as(base)
    inv = canonical_quaternion(quaternion_multiply(base, flip))
    val = subject.sample_valid(n_valid, gen)
    q = torch.cat([uni, band, inv, val])
    names = np.repeat(np.array(SET_NAMES), [n_uniform, n_band, n_inverted, n_valid])
    dist = torch.cat(
        [
            torch.full((n_uniform,), float("nan"), dtype=torch.float64),
            band_d,
            subject.boundary_distance_deg(inv)
            if n_inverted
            else torch.zeros(0, dtype=torch.float64),
            subject.boundary_distance_deg(val) if n_valid else torch.zeros(0, dtype=torch.float64),
        ]
    )
    return TestPoses(canonical_quaternion(q), subject.contains(q), names, dist)


def _save_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """An ``.npz`` with fixed zip timestamps, so the same arrays give the same bytes."""
    with atomic_write(path, "wb") as fh:
        with zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for name, arr in arrays.items():
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.ascontiguousarray(arr), allow_pickle=False)
                info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                zf.writestr(info, buf.getvalue())


_README = """Synthetic shoulder subject "{name}" (armtrack limits synth), seed {seed}.

subject.yaml      the subject's range of motion (SubjectROM, degrees); the ground truth.
trials.csv        range-of-motion trials as markers, mm, lab frame (Z up), {n_frames} frames,
                  marker noise {noise_mm} mm (Gaussian per coordinate), empty cell = missing.
                  Columns: frame, then <name>_x,_y,_z for {markers}.
                  Parts: circumduction at the elevation limit {p_c:.0%}, internal/external rotation
                  sweeps {p_r:.0%}, free motion {p_f:.0%}; about 2% nearly-straight-elbow frames and
                  0.3% frames with a missing marker.
trials_truth.npz  per frame: frame (int64), rotation (n,3,3) and quaternion (n,4, w x y z) of the
                  shoulder in the ISB thorax frame (X forward, Y up, Z right), elbow_flexion_deg,
                  part (0 circumduction, 1 rotation sweep, 2 free), thorax_rotation (R_lab_thorax),
                  thorax_origin_mm (IJ in the lab).
test_poses.npz    quaternion (n,4) float64 (w x y z, ISB thorax frame), label (bool, valid under the
                  truth), set (uniform | band | inverted | valid), signed_distance_deg (true geodesic
                  distance to the boundary, > 0 inside; NaN in the uniform set).
                  Sizes: {sizes}.
"""


def write_synthetic_subject(
    out_dir: str | Path,
    rom: SubjectROM | None = None,
    *,
    seed: int = 0,
    n_frames: int = 24000,
    noise_mm: float = 1.5,
    n_uniform: int = 200_000,
    n_band: int = 20_000,
    n_inverted: int = 10_000,
    n_valid: int = 20_000,
) -> Path:
    """Write a synthetic subject's truth, trials and test poses to ``out_dir`` (deterministic).

    Args:
        out_dir: the folder (created if needed).
        rom: the subject (default :class:`SubjectROM`).
        seed: seeds the trials and the test poses.
        n_frames, noise_mm: passed to :func:`generate_trials`.
        n_uniform, n_band, n_inverted, n_valid: passed to :func:`generate_test_poses`.

    Returns:
        ``out_dir`` as a :class:`~pathlib.Path`.
    """
    from armtrack.limits.io import write_markers_csv

    rom = SubjectROM() if rom is None else rom
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    subject = SyntheticSubject(rom)
    trials = generate_trials(subject, n_frames=n_frames, noise_mm=noise_mm, seed=seed)
    poses = generate_test_poses(
        subject,
        seed=seed,
        n_uniform=n_uniform,
        n_band=n_band,
        n_inverted=n_inverted,
        n_valid=n_valid,
    )
    save_config(rom, out / "subject.yaml")
    write_markers_csv(
        out / "trials.csv", {k: trials.markers[k] for k in MARKER_ORDER}, trials.frame_numbers
    )
    _save_npz(
        out / "trials_truth.npz",
        {
            "frame": trials.frame_numbers,
            "rotation": trials.rotations,
            "quaternion": trials.quaternions,
            "elbow_flexion_deg": trials.elbow_flexion_deg,
            "part": trials.part,
            "thorax_rotation": trials.thorax_rotation,
            "thorax_origin_mm": trials.thorax_origin_mm,
        },
    )
    _save_npz(
        out / "test_poses.npz",
        {
            "quaternion": poses.quaternions.numpy(),
            "label": poses.label.numpy(),
            "set": poses.set_name.astype("<U8"),
            "signed_distance_deg": poses.signed_distance_deg.numpy(),
        },
    )
    sizes = ", ".join(f"{n} {int((poses.set_name == n).sum())}" for n in SET_NAMES)
    text = _README.format(
        name=rom.name,
        seed=seed,
        n_frames=n_frames,
        noise_mm=noise_mm,
        markers=", ".join(MARKER_ORDER),
        p_c=PART_FRACTIONS["circumduction"],
        p_r=PART_FRACTIONS["rotation"],
        p_f=PART_FRACTIONS["free"],
        sizes=sizes,
    )
    with atomic_write(out / "README.txt") as f:
        f.write(text)
    return out


@dataclass(frozen=True)
class SyntheticSubjectFiles:
    """A synthetic subject read back from disk.

    Attributes:
        subject: the ground truth, rebuilt from ``subject.yaml``.
        test_poses: the labelled test poses.
        trials_csv: path of the marker CSV (read it with :func:`armtrack.limits.io.read_markers_csv`).
        truth: the arrays of ``trials_truth.npz`` (numpy).
        directory: the folder.
    """

    subject: SyntheticSubject
    test_poses: TestPoses
    trials_csv: Path
    truth: dict[str, np.ndarray]
    directory: Path


def load_synthetic_subject(directory: str | Path) -> SyntheticSubjectFiles:
    """Read a folder written by :func:`write_synthetic_subject`.

    Raises:
        FileNotFoundError: a file is missing (the message names it).
        limits.config.ConfigError: ``subject.yaml`` is invalid.
    """
    d = Path(directory)
    for name in ("subject.yaml", "trials.csv", "trials_truth.npz", "test_poses.npz"):
        if not (d / name).is_file():
            raise FileNotFoundError(
                f"{d / name}: not found; write the subject first (armtrack limits synth -o {d})"
            )
    rom = load_config(SubjectROM, d / "subject.yaml")
    with np.load(d / "test_poses.npz", allow_pickle=False) as z:
        poses = TestPoses(
            torch.as_tensor(z["quaternion"]),
            torch.as_tensor(z["label"]),
            z["set"].astype(str),
            torch.as_tensor(z["signed_distance_deg"]),
        )
    with np.load(d / "trials_truth.npz", allow_pickle=False) as z:
        truth = {k: z[k] for k in z.files}
    return SyntheticSubjectFiles(SyntheticSubject(rom), poses, d / "trials.csv", truth, d)
