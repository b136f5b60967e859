"""The limits workflows without the CLI: typed inputs, plain results, the project's exceptions,
and a progress callback that observes the fit without changing it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from armtrack.errors import InputError
from armtrack.limits import quaternion_to_matrix
from armtrack.limits import workflows as wf
from armtrack.limits.field_fit import (
    FitProgress,
    GuidedFitConfig,
    PaperFitConfig,
    fit_guided,
    fit_paper,
)
from armtrack.limits.io import write_markers_csv
from armtrack.limits.synth import SyntheticSubject

TINY = {"guided": {"steps": 20, "refine_rounds": 1, "refine_steps": 10, "grid": 32}}


@pytest.fixture(scope="module")
def poses_csv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Lab markers of 600 valid shoulder rotations (300 mm upper arm, elbow flexed 90°)."""
    q = SyntheticSubject().sample_valid(600, torch.Generator().manual_seed(0))
    r = quaternion_to_matrix(q).numpy()
    shoulder = np.tile([0.0, 1400.0, 200.0], (len(q), 1))
    elbow = shoulder + 300.0 * r[:, :, 0]
    wrist = elbow - 250.0 * r[:, :, 2]
    p = tmp_path_factory.mktemp("wf") / "poses.csv"
    write_markers_csv(p, {"shoulder": shoulder, "elbow": elbow, "wrist": wrist})
    return p


def _cloud(n: int = 800) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return 0.4 * x / x.norm(dim=-1, keepdim=True) * torch.rand(n, 1, generator=g).pow(1 / 3)


def test_progress_callback_does_not_change_the_guided_fit() -> None:
    cfg = GuidedFitConfig(grid=16, steps=10, refine_rounds=2, refine_steps=5, max_samples=300)
    seen: list[FitProgress] = []
    with_cb, _ = fit_guided(_cloud(300), cfg, progress=seen.append)
    without, _ = fit_guided(_cloud(300), cfg)
    assert torch.equal(with_cb.centres, without.centres)
    assert torch.equal(with_cb.radii, without.radii)
    assert seen and seen[0].round == 0 and all(p.max_rounds == 3 for p in seen)
    assert [p.round for p in seen] == sorted(p.round for p in seen)
    assert all(p.n_primitives >= 1 and np.isfinite(p.loss) for p in seen)


def test_progress_callback_does_not_change_the_paper_fit() -> None:
    cfg = PaperFitConfig(n_sectors=60, steps_per_round=10, final_steps=10, max_subdivisions=2)
    seen: list[FitProgress] = []
    with_cb, _ = fit_paper(_cloud(), cfg, progress=seen.append)
    without, _ = fit_paper(_cloud(), cfg)
    assert torch.equal(with_cb.centres, without.centres)
    assert torch.equal(with_cb.radii, without.radii)
    assert seen[0].round == 0 and seen[-1].round == cfg.max_subdivisions + 1


@pytest.fixture(scope="module")
def fitted(poses_csv: Path) -> tuple[object, list[FitProgress]]:
    """One short fit through the workflow, with the progress it reported."""
    cfg = wf.limits_config(overrides=[f"guided.{k}={v}" for k, v in TINY["guided"].items()])
    seen: list[FitProgress] = []
    return wf.fit_files([poses_csv], config=cfg, progress=seen.append), seen


def test_fit_files_reports_progress(fitted: tuple[object, list[FitProgress]]) -> None:
    model, seen = fitted
    assert seen and isinstance(seen[0], FitProgress) and seen[0].round == 0
    assert model.fit_report["frames"]["used"] == 600 and model.reference == "lab"


def test_check_file_and_summary(fitted: tuple[object, list[FitProgress]], tmp_path: Path) -> None:
    model, _ = fitted
    q = tmp_path / "q.csv"
    q.write_text("frame,w,x,y,z\n1,1,0,0,0\n2,,0,0,0\n")
    rows = wf.check_file(model, q)
    assert [r[0] for r in rows] == [1, 2] and rows[1][1] is None and rows[1][4]
    s = wf.check_summary(rows)
    assert s["frames"] == 2 and s["not_evaluated"] == 1 and s["valid"] + s["invalid"] == 1
    with pytest.raises(InputError, match="--side left"):
        wf.check_file(model, q, side="left")


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"inputs": []}, "no input files"),
        ({"inputs": ["nope.csv"]}, "not found"),
        ({"inputs": ["."]}, "is a folder"),
        ({"inputs": ["x.csv"], "side": "up"}, "--side"),
    ],
)
def test_fit_files_input_errors(kwargs: dict, needle: str) -> None:
    with pytest.raises(InputError, match=needle):
        wf.fit_files(**kwargs)


def test_require_output_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"is a folder.*give a file path, e.g. -o .*r\.csv"):
        wf.require_output_file(tmp_path, "result CSV", "r.csv")
    (tmp_path / "f").write_text("")
    with pytest.raises(InputError, match="is a file, not a folder"):
        wf.require_output_file(tmp_path / "f" / "x.csv", "result CSV", "x.csv")
    assert (
        wf.require_output_file(tmp_path / "new" / "x.csv", "x", "x") == tmp_path / "new" / "x.csv"
    )


def test_config_and_synth_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="--method"):
        wf.limits_config(method="fast")
    for kwargs, needle in (
        ({"frames": 0}, "--frames"),
        ({"noise_mm": float("nan")}, "--noise-mm"),
        ({"test_poses": 3}, "--test-poses"),
    ):
        with pytest.raises(InputError, match=needle):
            wf.synth_subject(tmp_path / "s", **kwargs)
    assert not (tmp_path / "s").exists()


def test_trial_quaternions_is_public(
    fitted: tuple[object, list[FitProgress]], tmp_path: Path
) -> None:
    model, _ = fitted
    d = wf.synth_subject(tmp_path / "s", frames=200, test_poses=20)
    q, report = wf.trial_quaternions(model, d)
    assert q.shape[-1] == 4 and report["used"] == q.shape[0] > 0


def test_workflows_import_no_cli() -> None:
    code = (
        "import sys, armtrack.limits.workflows; "
        "bad = [m for m in ('typer', 'rich', 'armtrack.cli_support') if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
