"""Quality of the joint-limit models on the default and held-out synthetic subjects.

For each subject (the default one, then ``--held-out`` subjects of the same kind drawn with
``SubjectROM.perturbed(seed)``): write the subject (trials + labelled test poses), fit the
``guided`` and the ``paper`` models and the three baselines on its trials, and score them all
against the truth with :func:`armtrack.limits.evaluate.evaluate`. Prints one table per subject and the
mean over held-out subjects, and writes everything as JSON.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_limits_quality.py            # ~5 min
    .venv/bin/python benchmarks/bench_limits_quality.py --held-out 0 --frames 24000  # default only
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import torch

from armtrack.fileio import atomic_write
from armtrack.limits import JointLimitModel, frames_from_markers
from armtrack.limits.baselines import EulerBox, NearestNeighbourField, SwingTwistCone
from armtrack.limits.evaluate import evaluate, format_table
from armtrack.limits.io import read_markers_csv
from armtrack.limits.synth import SubjectROM, load_synthetic_subject, write_synthetic_subject

COLUMNS = (
    "iou",
    "band_accuracy",
    "inverted_rejection",
    "valid_recall",
    "clamp_success",
    "clamp_success_when_rejected",
    "clamp_lands_inside",
    "clamp_excess_ratio",
    "clamp_excess_when_rejected",
)


def run_subject(rom: SubjectROM, workdir: Path, frames: int, seed: int) -> list[dict]:
    d = write_synthetic_subject(workdir / rom.name, rom, seed=seed, n_frames=frames)
    files = load_synthetic_subject(d)
    markers = read_markers_csv(files.trials_csv).markers
    rows_models: dict[str, object] = {}
    fit_seconds: dict[str, float] = {}
    for method in ("guided", "paper"):
        t = time.perf_counter()
        rows_models[method] = JointLimitModel.fit_markers(markers, {"method": method})
        fit_seconds[method] = time.perf_counter() - t
    quats = frames_from_markers(markers).quaternions
    for cls in (SwingTwistCone, NearestNeighbourField, EulerBox):
        t = time.perf_counter()
        m = cls.fit(quats)
        fit_seconds[m.name] = time.perf_counter() - t
        rows_models[m.name] = m
    rows = evaluate(rows_models, files)
    for r in rows:
        r["fit_seconds"] = fit_seconds.get(r["model"])
        r["subject"] = rom.name
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24000, help="trial frames per subject")
    ap.add_argument(
        "--held-out", type=int, default=2, help="held-out subjects (perturbed seeds 1..N)"
    )
    ap.add_argument("--seed", type=int, default=0, help="seed of trials and test poses")
    ap.add_argument("--out", default="results/bench_limits_quality.json")
    args = ap.parse_args()
    subjects = [SubjectROM()] + [
        SubjectROM().perturbed(seed=s) for s in range(1, args.held_out + 1)
    ]
    all_rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        for rom in subjects:
            rows = run_subject(rom, Path(tmp), args.frames, args.seed)
            all_rows += rows
            print(f"\n## {rom.name} ({args.frames} trial frames)\n")
            print(
                format_table([{k: r[k] for k in ("model", *COLUMNS, "fit_seconds")} for r in rows])
            )
    held = [r for r in all_rows if r["subject"] != "default"]
    mean_rows = []
    if held:
        for name in dict.fromkeys(r["model"] for r in held):
            rs = [r for r in held if r["model"] == name]
            mean_rows.append(
                {"model": name, **{c: sum(r[c] for r in rs) / len(rs) for c in COLUMNS}}
            )
        print(f"\n## mean over {len(subjects) - 1} held-out subjects\n")
        print(format_table(mean_rows))
    result = {
        "machine": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "processor": platform.processor(),
        },
        "frames": args.frames,
        "rows": all_rows,
        "held_out_mean": mean_rows,
    }
    with atomic_write(args.out) as f:
        json.dump(result, f, indent=1, default=str)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
