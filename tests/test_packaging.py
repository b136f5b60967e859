"""A plain (non-editable) install works, and our import names collide with nothing.

The wheel is built from this checkout and installed into a fresh virtual environment that sees
the dependencies of the test environment through a ``.pth`` file (no download, and not the
editable install: ``.pth`` files of a folder added that way are not processed). Commands then run
from another directory, so nothing can come from the checkout.
"""

from __future__ import annotations

import importlib.metadata
import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _run(cmd: list[str], cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    res = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)
    assert res.returncode == 0, (
        f"{' '.join(cmd)} failed:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    )
    return res


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv with the wheel of this checkout installed; returns its ``bin`` folder."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"  # a copy: an in-tree build would leave build/ (and stale files) in REPO
    for name in ("armtrack", "limits", "tracker", "configs"):
        shutil.copytree(REPO / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
          "-w", str(tmp / "dist"), str(src)], cwd=tmp)  # fmt: skip
    (wheel,) = (tmp / "dist").glob("armtrack-*.whl")
    env_dir = tmp / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    # The fresh venv's own pip installs the wheel (a pip of this environment would uninstall
    # the editable install here first), and only then does the venv see our dependencies.
    _run([str(py), "-m", "pip", "install", "--no-deps", "--no-index", "-q", str(wheel)], cwd=tmp)
    site = Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                     cwd=tmp).stdout.strip())  # fmt: skip
    (site / "test_deps.pth").write_text(sysconfig.get_path("purelib") + "\n")
    return env_dir / "bin"


def test_wheel_holds_the_packages_and_the_default_configs(installed: Path, tmp_path: Path) -> None:
    code = (
        "import armtrack, armtrack.limits, armtrack.tracker, armtrack.resources as r\n"
        "print(armtrack.__file__); print(armtrack.limits.__file__); print(r.CONFIGS)\n"
        "print(r.checkout_root()); print(r.config_file('track/default.yaml').is_file())\n"
        "print(r.config_file('markersets/cmu.yaml').is_file())\n"
    )
    out = _run([str(installed / "python"), "-c", code], cwd=tmp_path).stdout.split("\n")
    for line in out[:3]:
        assert str(REPO) not in line and "site-packages" in line, out
    assert out[3:6] == ["None", "True", "True"], out


def test_installed_cli_runs_from_another_directory(installed: Path, tmp_path: Path) -> None:
    res = _run([str(installed / "armtrack"), "--help"], cwd=tmp_path)
    assert "limits" in res.stdout and "track" in res.stdout
    _run([str(installed / "armtrack"), "limits", "synth", "-o", "subject", "--threads", "1"],
         cwd=tmp_path)  # fmt: skip
    assert (tmp_path / "subject" / "trials.csv").is_file()


def test_pypi_limits_and_ours_live_side_by_side(tmp_path: Path) -> None:
    """The rate-limiting library ``limits`` (a dev dependency, for this test) and armtrack's
    joint limits import together and are different packages."""
    importlib.metadata.version("limits")  # installed by the dev extra
    code = (
        "import limits, armtrack.limits\n"
        "assert limits.__file__ != armtrack.limits.__file__\n"
        "print(limits.parse('10/minute').amount, armtrack.limits.JointLimitModel.__name__)\n"
    )
    res = _run([sys.executable, "-c", code], cwd=tmp_path)
    assert res.stdout.split() == ["10", "JointLimitModel"]
