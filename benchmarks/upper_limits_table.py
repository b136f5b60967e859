"""The upper-body results table: an ``armtrack batch configs/experiments/upper_limits.yaml`` run
summarised per scene and setting, with bootstrap confidence intervals over the runs.

Reads ``RUNS/summary.csv`` (the flat upper-body columns of
:data:`armtrack.tracker.fitting.upper_metrics.UPPER_METRIC_COLUMNS`) and each run's
``metrics.json`` (half-turn and backwards-elbow counts, to pool rates over runs); prints a
Markdown table per scene (mean over the noise seeds) and one for the test family — every scene
but ``--train`` (the scene settings were looked at on) — with 95% percentile-bootstrap intervals
over the runs (``--resamples``, seeded); writes JSON (``--out``).

Usage::

    python benchmarks/upper_limits_table.py [RUNS] [--train upper_reach] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from armtrack.fileio import atomic_write  # noqa: E402

VALUES = (
    "half_turn_rate",
    "backwards_elbow_rate",
    "mpjpe_mm_mean",
    "right_twist_deg_median",
    "thorax_position_mm_median",
    "thorax_orientation_deg_median",
    "sizes_max_abs_percent",
)


def _bootstrap(x: np.ndarray, resamples: int, seed: int) -> tuple[float, float]:
    """95% percentile interval of the mean of ``x`` (NaN-free)."""
    if len(x) < 2:
        return (float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), size=(resamples, len(x)))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(lo), float(hi)


def _counts(run_dir: Path) -> dict[str, int]:
    m = json.loads((run_dir / "metrics.json").read_text())
    return {
        "half_turn": int(m["half_turn"]["count"]),
        "half_turn_frames": int(m["half_turn"]["frames"]),
        "backwards": int(m["backwards_elbow"]["count"]),
        "backwards_frames": int(m["backwards_elbow"]["frames"]),
        "size_errors": m.get("sizes", {}).get("percent", {}),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="?", default=str(REPO / "results" / "batch" / "upper_limits"))
    ap.add_argument("--train", default="upper_reach", help="scene kept out of the test family")
    ap.add_argument("--resamples", type=int, default=10000)
    ap.add_argument("--out", default=str(REPO / "results" / "upper_limits_table.json"))
    args = ap.parse_args()
    runs = Path(args.runs)
    with open(runs / "summary.csv", encoding="utf-8") as fh:
        rows = [r for r in csv.DictReader(fh) if r["status"] == "done"]
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in rows:
        rec = {k: float(r[k]) if r[k] not in ("", None) else float("nan") for k in VALUES}
        rec.update(_counts(runs / "runs" / r["run_id"]))
        rec["scene"], rec["setting"] = r["motion"], r["setting"]
        groups[(r["motion"], r["setting"])].append(rec)
    out: dict[str, dict] = {"per_scene": {}, "test_family": {}}
    print(
        "| scene | setting | runs | half-turns | backwards elbows | MPJPE mm | R twist median ° | thorax mm / ° | largest size error % |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for (scene, setting), recs in sorted(groups.items()):
        ht = sum(r["half_turn"] for r in recs), sum(r["half_turn_frames"] for r in recs)
        bw = sum(r["backwards"] for r in recs), sum(r["backwards_frames"] for r in recs)
        mean = {k: float(np.nanmean([r[k] for r in recs])) for k in VALUES}
        out["per_scene"][f"{scene}/{setting}"] = {
            "runs": len(recs),
            "half_turns": ht,
            "backwards": bw,
            **mean,
        }
        print(
            f"| {scene} | {setting} | {len(recs)} | {ht[0]}/{ht[1]} | {bw[0]}/{bw[1]} | "
            f"{mean['mpjpe_mm_mean']:.1f} | {mean['right_twist_deg_median']:.1f} | "
            f"{mean['thorax_position_mm_median']:.1f} / {mean['thorax_orientation_deg_median']:.1f} | "
            f"{mean['sizes_max_abs_percent']:.1f} |"
        )
    print()
    print(f"Test family (every scene but {args.train}), mean over runs [95% bootstrap interval]:")
    print()
    print(
        "| setting | runs | half-turn rate | backwards-elbow rate | MPJPE mm | R twist median ° | thorax mm | thorax ° |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for setting in sorted({s for _, s in groups}):
        recs = [
            r for (sc, st), rs in groups.items() if st == setting and sc != args.train for r in rs
        ]
        if not recs:
            continue
        cells, doc = [], {"runs": len(recs)}
        for k in VALUES[:-1]:  # every value but the size error (pooled separately below)
            x = np.array([r[k] for r in recs], dtype=float)
            x = x[np.isfinite(x)]
            lo, hi = _bootstrap(x, args.resamples, 0)
            m = float(x.mean()) if len(x) else float("nan")
            doc[k] = {"mean": m, "ci95": [lo, hi]}
            pct = k.endswith("_rate")
            f = (lambda v: f"{100 * v:.1f}%") if pct else (lambda v: f"{v:.1f}")
            cells.append(f"{f(m)} [{f(lo)}, {f(hi)}]")
        out["test_family"][setting] = doc
        print(f"| {setting} | {len(recs)} | " + " | ".join(cells) + " |")
    sizes = defaultdict(list)
    for recs in groups.values():
        for r in recs:
            for k, v in r["size_errors"].items():
                sizes[k].append(v)
    print()
    print(
        "Body-measure errors over all runs (%), median [min, max]: "
        + "; ".join(
            f"{k.removesuffix('_mm')} {np.median(v):+.1f} [{min(v):+.1f}, {max(v):+.1f}]"
            for k, v in sorted(sizes.items())
        )
    )
    out["size_errors_percent"] = {
        k: {"median": float(np.median(v)), "min": min(v), "max": max(v)} for k, v in sizes.items()
    }
    dest = Path(args.out)
    dest.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(dest) as fh:
        json.dump(out, fh, indent=1)
    print(f"\nwrote {dest}")


if __name__ == "__main__":
    main()
