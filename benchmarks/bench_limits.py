"""Joint-limit model throughput: fit time, contains / penalty+grad / project / distance_deg rates.

Each figure stands beside a plain baseline measured in the same run where one exists:

* ``fit`` — ``armtrack limits fit``'s path (:func:`armtrack.limits.workflows.fit_files`, default config) on the
  default synthetic subject's ``trials.csv`` (``--frames``, default 24 000); baselines: fitting
  the three baseline models on the same frames;
* ``contains`` — the model's lookup grid (:meth:`JointLimitModel.contains`) vs the exact field
  (``model.level(q) >= 0``, every primitive) vs the nearest-neighbour baseline's ``contains``,
  on ``--n`` uniform quaternions (default 2 000 000); the grid and the exact answers must agree;
* ``penalty+grad`` — ``model.penalty(q).sum().backward()`` (``--n-penalty`` uniform
  quaternions), also with ``check=False`` (the unchecked fast path, same gradient); reference:
  the penalty without grad;
* ``project`` — on invalid poses (``--n-project``, uniform rejected by the model), with both
  methods (``"samples"``, the default, where the model stores clamp samples; ``"gradient"``) vs
  the nearest-neighbour and swing-twist-cone baselines' clamps;
* ``distance_deg`` — on ``--n-project`` uniform poses (no baseline computes a distance).

Rates are the best of ``--repeat`` runs. Torch runs with ``torch.get_num_threads()`` threads
(set ``OMP_NUM_THREADS`` to change it); the number is in the output.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/bench_limits.py [--frames 24000] [--n 2000000]
        [--n-project 20000] [--repeat 3] [--model MODEL.json] [--out results/bench_limits.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from armtrack.fileio import json_safe  # noqa: E402
from armtrack.limits import JointLimitModel, random_quaternion  # noqa: E402
from armtrack.limits.baselines import EulerBox, NearestNeighbourField, SwingTwistCone  # noqa: E402
from armtrack.limits.synth import SyntheticSubject, write_synthetic_subject  # noqa: E402
from armtrack.limits.workflows import fit_files, trial_quaternions  # noqa: E402


def best_of(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    """Smallest wall time of ``repeat`` calls, and the last result."""
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=24000, help="trial frames of the subject fitted")
    ap.add_argument("--n", type=int, default=2_000_000, help="uniform quaternions for contains")
    ap.add_argument("--n-penalty", type=int, default=200_000, help="quaternions for penalty+grad")
    ap.add_argument("--n-project", type=int, default=20_000, help="poses for project / distance")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument(
        "--model", type=Path, default=None, help="use this model instead of timing a fit"
    )
    ap.add_argument("--out", type=Path, default=REPO / "results" / "bench_limits.json")
    args = ap.parse_args(argv)

    results: dict[str, Any] = {
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "args": {k: str(v) for k, v in vars(args).items()},
        "rows": [],
    }
    rows: list[dict[str, Any]] = results["rows"]

    def row(op: str, impl: str, n: int, seconds: float, **extra: Any) -> None:
        rows.append(
            {"op": op, "impl": impl, "n": n, "seconds": seconds, "per_s": n / seconds, **extra}
        )
        print(
            f"  {op:<13} {impl:<34} {n:>9,d} in {seconds:8.3f} s  {n / seconds:>13,.0f}/s",
            flush=True,
        )

    print(f"torch threads: {results['threads']}")
    with tempfile.TemporaryDirectory() as tmp:
        subject = write_synthetic_subject(
            Path(tmp) / "subject",
            n_frames=args.frames,
            n_uniform=100,
            n_band=20,
            n_inverted=10,
            n_valid=10,
        )
        if args.model is not None:
            model = JointLimitModel.load(args.model)
        else:
            t0 = time.perf_counter()
            try:
                model = fit_files([subject / "trials.csv"])
                row(
                    "fit",
                    f"model ({model.method}, default config)",
                    args.frames,
                    time.perf_counter() - t0,
                    primitives=model.blobs.n_primitives,
                    frames_used=model.fit_report["frames"]["used"],
                )
            except ValueError as err:  # the trials cannot be fitted: time a fit on valid poses
                print(f"  fit on trials.csv refused ({err}); fitting on valid poses instead")
                results["fit_error"] = str(err)
                qv = SyntheticSubject().sample_valid(args.frames, torch.Generator().manual_seed(0))
                t0 = time.perf_counter()
                model = JointLimitModel.fit(qv)
                row(
                    "fit",
                    f"model ({model.method}, default, valid poses)",
                    args.frames,
                    time.perf_counter() - t0,
                    primitives=model.blobs.n_primitives,
                )
        q_trials, _ = trial_quaternions(model, subject)
    baselines = {}
    for cls in (EulerBox, SwingTwistCone, NearestNeighbourField):
        t0 = time.perf_counter()
        baselines[cls.__name__] = cls.fit(q_trials)
        row("fit", f"baseline {cls.__name__}", len(q_trials), time.perf_counter() - t0)

    gen = torch.Generator().manual_seed(0)
    q = random_quaternion(args.n, generator=gen, dtype=torch.float64)
    model.contains(q[:1000])  # build the lookup grid outside the timing
    t_grid, inside = best_of(lambda: model.contains(q), args.repeat)
    row(
        "contains",
        "model lookup grid",
        args.n,
        t_grid,
        inside_fraction=float(inside.double().mean()),
    )
    t_exact, exact = best_of(lambda: model.level(q) >= 0, args.repeat)
    agree = bool(torch.equal(inside, exact))
    row("contains", "model exact level(q) >= 0", args.n, t_exact, agrees_with_grid=agree)
    q32 = q.float()
    model.contains(q32[:1000])
    t32, _ = best_of(lambda: model.contains(q32), args.repeat)
    row("contains", "model lookup grid, float32", args.n, t32)
    n_nn = min(args.n, 500_000)
    t_nn, _ = best_of(lambda: baselines["NearestNeighbourField"].contains(q[:n_nn]), args.repeat)
    row("contains", "baseline NearestNeighbourField", n_nn, t_nn)
    t_cone, _ = best_of(lambda: baselines["SwingTwistCone"].contains(q), args.repeat)
    row("contains", "baseline SwingTwistCone", args.n, t_cone)

    qp = q[: args.n_penalty]

    def pen_grad() -> torch.Tensor:
        x = qp.clone().requires_grad_(True)
        model.penalty(x).sum().backward()
        return x.grad

    t_pg, grad = best_of(pen_grad, args.repeat)
    row(
        "penalty+grad",
        "model penalty + backward",
        len(qp),
        t_pg,
        finite=bool(torch.isfinite(grad).all()),
    )

    def pen_grad_unchecked() -> torch.Tensor:
        x = qp.clone().requires_grad_(True)
        model.penalty(x, check=False).sum().backward()
        return x.grad

    t_pgu, grad_u = best_of(pen_grad_unchecked, args.repeat)
    row(
        "penalty+grad",
        "model penalty(check=False) + backward",
        len(qp),
        t_pgu,
        max_grad_difference=float((grad_u - grad).abs().max()),
    )
    t_p, _ = best_of(lambda: model.penalty(qp), args.repeat)
    row("penalty", "model penalty, no grad (reference)", len(qp), t_p)

    bad = q[~inside][: args.n_project]
    methods = ["samples", "gradient"] if model.clamp_samples is not None else ["gradient"]
    for method in methods:
        model.project(bad[:10], method=method)  # build the k-d tree outside the timing
        t_proj, proj = best_of(lambda method=method: model.project(bad, method=method), args.repeat)
        row(
            "project",
            f"model project {method} (invalid)",
            len(bad),
            t_proj,
            method=method,
            lands_inside=float(model.contains(proj).double().mean()),
        )
    for name in ("NearestNeighbourField", "SwingTwistCone"):
        t_b, _ = best_of(lambda name=name: baselines[name].project(bad), args.repeat)
        row("project", f"baseline {name}", len(bad), t_b)
    qd = q[: args.n_project]
    t_d, _ = best_of(lambda: model.distance_deg(qd), args.repeat)
    row("distance_deg", "model distance_deg", len(qd), t_d)

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(json_safe(results), indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
