"""Ground truth for joint limits: a synthetic shoulder with a known range of motion.

* :mod:`armtrack.limits.synth.subject` — :class:`SubjectROM` (the parameters) and
  :class:`SyntheticSubject` (membership, swing/twist angles, margins, uniform sampling, nearest
  valid orientation);
* :mod:`armtrack.limits.synth.trials` — range-of-motion trials as lab markers (:func:`generate_trials`);
* :mod:`armtrack.limits.synth.dataset` — labelled test poses (:func:`generate_test_poses`) and a subject's
  files on disk (:func:`write_synthetic_subject`, :func:`load_synthetic_subject`).

Quaternions are (w, x, y, z), real part first, shape ``(..., 4)``, in the ISB thorax frame of
:mod:`armtrack.limits.frames`; angles are in degrees unless a name ends in ``_rad``.
"""

from armtrack.limits.rotations import compose_swing_twist, decompose_swing_twist
from armtrack.limits.synth.dataset import (
    SET_NAMES,
    SyntheticSubjectFiles,
    TestPoses,
    generate_test_poses,
    load_synthetic_subject,
    write_synthetic_subject,
)
from armtrack.limits.synth.subject import SubjectROM, SyntheticSubject
from armtrack.limits.synth.trials import THORAX_MARKER_POSITIONS_MM, Trials, generate_trials

__all__ = [
    "SET_NAMES",
    "THORAX_MARKER_POSITIONS_MM",
    "SubjectROM",
    "SyntheticSubject",
    "SyntheticSubjectFiles",
    "TestPoses",
    "Trials",
    "compose_swing_twist",
    "decompose_swing_twist",
    "generate_test_poses",
    "generate_trials",
    "load_synthetic_subject",
    "write_synthetic_subject",
]
