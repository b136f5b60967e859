"""Models judged on real recordings: fit on each real file, then ``evaluate_sessions`` on it.

For each file of ``../shared/realdata`` with a full arm: fit a model (``armtrack limits fit``'s
workflow), then cross-validate it by time blocks (held-out acceptance, half- and quarter-turn
rejection), evaluate the model itself on all frames, and measure coverage. Prints a Markdown
table and writes JSON (and one picture per file) into ``--out``.

    .venv/bin/python benchmarks/bench_limits_realdata.py [--quick] [--only pyomeca] [--out DIR]

``--quick`` fits with 60 guided steps and no refinement rounds (minutes instead of the default
settings' tens of minutes on 2 cores); the JSON records which settings were used.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from armtrack.fileio import write_json
from armtrack.limits import workflows as wf
from armtrack.limits.realdata import evaluate_sessions

ROOT = Path(__file__).resolve().parents[1]
REALDATA = ROOT.parent / "shared" / "realdata"

#: name → (file under realdata, marker set, units)
CASES = {
    "cmu": ("cmu_c3d/cmu_02_05.c3d", "cmu", None),
    "pyomeca": ("pyomeca/markers_analogs.c3d", "pyomeca", None),
    "aberdeen": ("aberdeen_nl001/ABD_NL001_FP03.trc", "aberdeen", "m"),
}

QUICK = ["guided.steps=60", "guided.refine_rounds=0"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short fits (60 steps, no refinement)")
    ap.add_argument("--only", action="append", choices=sorted(CASES), help="run only these")
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "bench_limits_realdata")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if not REALDATA.is_dir():
        raise SystemExit(f"{REALDATA}: real data folder not found")
    args.out.mkdir(parents=True, exist_ok=True)
    cfg = wf.limits_config(None, QUICK if args.quick else [])
    results = {}
    for name in args.only or list(CASES):
        rel, markerset, units = CASES[name]
        path = REALDATA / rel
        t0 = time.perf_counter()
        model = wf.fit_files([path], config=cfg, markerset=markerset, units=units)
        fit_s = time.perf_counter() - t0
        res = evaluate_sessions(
            model,
            [path],
            markerset=markerset,
            units=units,
            folds=args.folds,
            figure=args.out / f"{name}.png",
        )
        res["fit_seconds"] = fit_s
        res["eval_seconds"] = time.perf_counter() - t0 - fit_s
        res["fit_frames"] = model.fit_report["frames"]
        results[name] = res
        write_json(args.out / "realdata.json", {"quick": args.quick, "results": results})
    head = (
        "| file | frames used / in | dropped | held-out accepted (min block) | half turn rejected "
        "| quarter turn rejected | model on all: accepted / half turn rejected | coverage "
        "(of model / of grid) |"
    )
    lines = [head, "|" + "---|" * 8]
    for name, r in results.items():
        o, a, fr = r["overall"], r["model_on_all"], r["fit_frames"]
        drops = ", ".join(f"{v} {k}" for k, v in fr["dropped_by_reason"].items()) or "none"
        cov, span = r["coverage"]["fraction"], r["coverage"]["grid_span"]
        lines.append(
            f"| {CASES[name][0]} | {fr['used']} / {fr['frames']} | {drops} | "
            f"{o['accepted']:.3f} ({o['accepted_min']:.3f}) | {o['half_turn_rejected']:.3f} | "
            f"{o['quarter_turn_rejected']:.3f} | {a['accepted']:.3f} / {a['half_turn_rejected']:.3f} "
            f"| {cov:.2f} / {span:.3f} |"
        )
    print(f"settings: {'quick (' + ', '.join(QUICK) + ')' if args.quick else 'defaults'}")
    print("\n".join(lines))
    print(f"wrote {args.out / 'realdata.json'}")


if __name__ == "__main__":
    main()
