"""Do learned limits fix the twist ambiguity? The prior study's report, from an
``armtrack batch configs/experiments/prior_study.yaml`` run.

Per run, the per-frame errors are recomputed from ``poses.json`` and the scene's truth with the
project's one definition (:func:`armtrack.tracker.fitting.upper_metrics.per_frame_errors`; scoring
only). Then, on the **test family** (suite seed ``--test-seed``, never looked at while choosing
settings), per setting (prior) and scene family:

* ``inverted``: frames with a half turn (twist error > 90° where the true flexion ≥ 30°) or a
  backwards elbow (fitted flexion < −10°), either arm, over the frames scored;
* ``twist``: the median twist error on observable frames (°); ``mpjpe``: mean MPJPE (mm);
* ``false corrections``: frames the ``no_limits`` run of the same scene got right (no inversion,
  twist error ≤ 30° where observable) and this prior's run got wrong (inverted) — the prior
  pulling a correct fit away — over the frames scored;
* paired differences against the guided field per scene (``inverted`` rate and MPJPE), and the
  MPJPE each prior adds on the ``ordinary`` family against ``no_limits``, with 95% percentile
  bootstrap intervals over scenes (``--resamples``, seeded).

Prints Markdown tables, writes JSON (``--out``) and a figure of the inverted rate against the
difficulty (the families, and the hidden twist of the ``trap`` family) per prior (``--figure``).

Usage::

    python benchmarks/prior_study_report.py [RUNS] [--test-seed 1,2] [--out FILE.json]
        [--figure FILE.png]
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections import defaultdict
from pathlib import Path
from types import SimpleNamespace

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from armtrack.fileio import atomic_write  # noqa: E402

BASE = "no_limits"
REFERENCE = "guided"
CORRECT_TWIST_DEG = 30.0


def _bootstrap(
    x: np.ndarray, resamples: int, seed: int = 0, *, median: bool = False
) -> tuple[float, float]:
    """95% percentile interval of the mean (or median) of ``x`` (NaN-free); NaNs with fewer
    than 2."""
    x = x[np.isfinite(x)]
    if len(x) < 2:
        return (float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    draws = x[rng.integers(0, len(x), size=(resamples, len(x)))]
    means = np.median(draws, axis=1) if median else draws.mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(lo), float(hi)


def _frame_errors(runs: Path, row: dict[str, str]) -> dict[str, np.ndarray]:
    """Per-frame flags and errors of one run (both arms pooled as ``(F, 2)``)."""
    from armtrack.tracker.fitting.upper_metrics import EXCLUDED_STATUS, per_frame_errors
    from armtrack.tracker.stages.upper_track import estimate_track, truth_track
    from armtrack.tracker.synthetic.scene_dir import SceneDir

    run = runs / "runs" / row["run_id"]
    doc = json.loads((run / "poses.json").read_text())
    scene = SceneDir(doc["scene"])
    frames = doc["frames"]
    status = np.array([f["status"] for f in frames])
    est = estimate_track([_pose(f) for f in frames])
    truth, _ = truth_track(scene, [f["frame"] for f in frames])
    e = per_frame_errors(est, truth)
    keep = ~np.isin(status, EXCLUDED_STATUS)
    inverted = (e["inverted"] > 0).any(axis=1) & keep
    twist = e["twist_deg"]
    wrong_twist = np.where(np.isfinite(twist), twist > CORRECT_TWIST_DEG, False).any(axis=1)
    return {
        "scored": keep,
        "inverted": inverted,
        "correct": keep & ~inverted & ~wrong_twist,
        "twist": np.where(keep[:, None], twist, np.nan),
        "mpjpe": np.where(keep, e["mpjpe_mm"], np.nan),
    }


def _pose(d: dict) -> SimpleNamespace:
    """A ``poses.json`` frame as the attributes :func:`estimate_track` reads (``null`` → NaN)."""

    def floats(v: object) -> object:
        return (
            tuple(floats(x) for x in v) if isinstance(v, list) else float("nan" if v is None else v)
        )  # type: ignore[arg-type]

    keys = ("thorax_rotvec_rad", "thorax_translation_mm", "shoulder_quaternion_wxyz")
    keys += ("elbow_flexion_deg", "pronation_deg")
    return SimpleNamespace(
        **{k: floats(d[k]) for k in keys}, joints_mm=floats(list(d["joints_mm"].values()))
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="?", default=str(REPO / "results" / "batch" / "prior_study"))
    ap.add_argument(
        "--test-seed", default="1,2", help="suite seeds of the reported family, comma-separated"
    )
    ap.add_argument("--resamples", type=int, default=10000)
    ap.add_argument("--out", default=str(REPO / "results" / "prior_study.json"))
    ap.add_argument(
        "--figure", default=str(REPO / "benchmarks" / "figures" / "prior_study_difficulty.png")
    )
    args = ap.parse_args()
    runs = Path(args.runs)
    with open(runs / "summary.csv", encoding="utf-8") as fh:
        rows = [r for r in csv.DictReader(fh)]
    failed = [r["run_id"] for r in rows if r["status"] != "done"]
    rows = [r for r in rows if r["status"] == "done"]
    per: dict[tuple[str, str], dict] = {}  # (scene, setting) -> frame errors
    meta: dict[str, dict[str, str]] = {}
    for r in rows:
        per[(r["scene"], r["setting"])] = _frame_errors(runs, r)
        meta[r["scene"]] = {
            k.removeprefix("suite."): v for k, v in r.items() if k.startswith("suite.")
        }
    settings = sorted({s for _, s in per})
    test_seeds = {t.strip() for t in args.test_seed.split(",")}
    test = sorted(sc for sc, m in meta.items() if m.get("seed") in test_seeds)
    train = sorted(sc for sc in meta if sc not in test)
    out: dict[str, object] = {
        "runs": str(runs),
        "test_scenes": test,
        "training_scenes": train,
        "failed_runs": failed,
        "definitions": {
            "inverted": "half turn (twist error > 90 deg, true flexion >= 30 deg) or backwards "
            "elbow (fitted flexion < -10 deg), either arm",
            "false_correction": f"{BASE} correct (not inverted, twist error <= "
            f"{CORRECT_TWIST_DEG:g} deg where observable) and this setting inverted, same frame",
        },
    }

    def scene_values(setting: str, scenes: list[str]) -> dict[str, np.ndarray]:
        v: dict[str, list[float]] = defaultdict(list)
        for sc in scenes:
            e, b = per.get((sc, setting)), per.get((sc, BASE))
            if e is None:
                continue
            n = max(int(e["scored"].sum()), 1)
            v["inverted"].append(e["inverted"].sum() / n)
            v["twist"].append(
                float(np.nanmedian(e["twist"])) if np.isfinite(e["twist"]).any() else np.nan
            )
            v["mpjpe"].append(float(np.nanmean(e["mpjpe"])))
            if b is not None and len(b["correct"]) == len(e["inverted"]):
                v["false"].append(float((b["correct"] & e["inverted"]).sum()) / n)
            else:
                v["false"].append(np.nan)
        return {k: np.asarray(x, dtype=float) for k, x in v.items()}

    def cell(x: np.ndarray, pct: bool = False, median: bool = False) -> str:
        stat = np.nanmedian if median else np.nanmean
        m = float(stat(x)) if np.isfinite(x).any() else float("nan")
        lo, hi = _bootstrap(x, args.resamples, median=median)
        f = (lambda v: f"{100 * v:.1f}%") if pct else (lambda v: f"{v:.1f}")
        return f"{f(m)} [{f(lo)}, {f(hi)}]"

    print(f"Test family: {len(test)} scenes ({', '.join(test)}); mean over scenes [95% bootstrap]")
    print()
    print("| setting | inverted frames | false corrections | twist median ° | MPJPE mm (median) |")
    print("|---|---|---|---|---|")
    table = {}
    for st in settings:
        v = scene_values(st, test)
        if not len(v.get("inverted", [])):
            continue
        table[st] = {
            k: {"mean": float(np.nanmean(x)), "ci95": _bootstrap(x, args.resamples)}
            for k, x in v.items()
        }
        print(
            f"| {st} | {cell(v['inverted'], True)} | {cell(v['false'], True)} | "
            f"{cell(v['twist'])} | {cell(v['mpjpe'], median=True)} |"
        )
    out["test_family"] = table

    # paired against the guided field, per test scene
    print()
    print(f"Paired against {REFERENCE} (setting − {REFERENCE}, per test scene):")
    print()
    print("| setting | Δ inverted frames | Δ MPJPE mm (median) |")
    print("|---|---|---|")
    ref = scene_values(REFERENCE, test)
    paired = {}
    for st in settings:
        if st == REFERENCE:
            continue
        v = scene_values(st, test)
        if len(v.get("inverted", [])) != len(ref.get("inverted", [])):
            continue
        d_inv, d_mp = v["inverted"] - ref["inverted"], v["mpjpe"] - ref["mpjpe"]
        paired[st] = {
            "inverted": {
                "mean": float(np.nanmean(d_inv)),
                "ci95": _bootstrap(d_inv, args.resamples),
            },
            "mpjpe_mm": {"mean": float(np.nanmean(d_mp)), "ci95": _bootstrap(d_mp, args.resamples)},
        }
        print(f"| {st} | {cell(d_inv, True)} | {cell(d_mp, median=True)} |")
    out["paired_vs_guided"] = paired

    # the cost on ordinary motion, against no limits
    ordinary = [sc for sc in test if meta[sc].get("family") == "ordinary"]
    cost = {}
    if ordinary:
        base = scene_values(BASE, ordinary)
        print()
        print(f"Cost on ordinary motion ({', '.join(ordinary)}), MPJPE − {BASE}:")
        print()
        for st in settings:
            v = scene_values(st, ordinary)
            if st == BASE or len(v.get("mpjpe", [])) != len(base["mpjpe"]):
                continue
            d = v["mpjpe"] - base["mpjpe"]
            cost[st] = {"mean": float(np.nanmean(d)), "ci95": _bootstrap(d, args.resamples)}
            print(f"- {st}: {cell(d)} mm")
    out["ordinary_cost_mm"] = cost

    # per family (difficulty), every scene of the test family
    families = sorted({meta[sc].get("family", "?") for sc in test})
    by_family: dict[str, dict[str, float]] = {}
    print()
    print("Inverted frames per family (test family):")
    print()
    print("| setting | " + " | ".join(families) + " |")
    print("|---|" + "---|" * len(families))
    for st in settings:
        row = {}
        for fam in families:
            scs = [sc for sc in test if meta[sc].get("family") == fam]
            v = scene_values(st, scs)
            row[fam] = (
                float(np.nanmean(v["inverted"])) if len(v.get("inverted", [])) else float("nan")
            )
        by_family[st] = row
        print(f"| {st} | " + " | ".join(f"{100 * row[f]:.1f}%" for f in families) + " |")
    out["inverted_by_family"] = by_family
    _figure(Path(args.figure), by_family, families, per, meta, settings)
    out["figure"] = args.figure

    dest = Path(args.out)
    dest.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(dest) as fh:
        json.dump(out, fh, indent=1)
    print(f"\nwrote {dest} and {args.figure}")


def _figure(
    path: Path,
    by_family: dict[str, dict[str, float]],
    families: list[str],
    per: dict[tuple[str, str], dict],
    meta: dict[str, dict[str, str]],
    settings: list[str],
) -> None:
    """Inverted rate per family and, for every trap scene, against the hidden twist."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.2), gridspec_kw={"width_ratios": [2, 1]})
    w = 0.8 / max(len(settings), 1)
    x = np.arange(len(families))
    for i, st in enumerate(settings):
        a.bar(x + i * w, [100 * by_family[st][f] for f in families], w, label=st)
    a.set_xticks(x + 0.4 - w / 2, families, rotation=20)
    a.set_ylabel("inverted frames (%)")
    a.set_title("test family, per scene family")
    a.legend(fontsize=7, ncol=2, loc="upper left")
    traps = sorted(
        (float(m["straight_twist_deg"]), sc)
        for sc, m in meta.items()
        if m.get("family") == "trap" and m.get("straight_twist_deg")
    )
    for st in settings:
        pts = [
            (tw, 100 * per[(sc, st)]["inverted"].sum() / max(per[(sc, st)]["scored"].sum(), 1))
            for tw, sc in traps
            if (sc, st) in per
        ]
        if pts:  # each seed a point, the mean over the seeds of a twist a line
            twists = sorted({tw for tw, _ in pts})
            means = [np.mean([v for t, v in pts if t == tw]) for tw in twists]
            (line,) = b.plot(twists, means, "-", label=st)
            b.plot(*zip(*pts, strict=True), "o", color=line.get_color(), alpha=0.6)
    b.set_xlabel("hidden straight-arm twist (°), trap scenes (all seeds)")
    b.set_ylabel("inverted frames (%)")
    b.set_title("difficulty: the hidden twist")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".partial.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


if __name__ == "__main__":
    main()
