"""Every docstring example of every armtrack module runs (doctest), found by walking the
packages, so that a module added later is covered without listing it here."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import armtrack


def _modules() -> list[str]:
    # armtrack.limits and armtrack.tracker live in folders of their own (package-dir), so each
    # root is walked separately.
    names = ["armtrack", "armtrack.limits", "armtrack.tracker"]
    names += [m.name for m in pkgutil.iter_modules(armtrack.__path__, "armtrack.")]
    for root in ("armtrack.limits", "armtrack.tracker"):
        pkg = importlib.import_module(root)
        names += [m.name for m in pkgutil.walk_packages(pkg.__path__, f"{root}.")]
    return sorted(set(names) - {"armtrack.configs"})


MODULES = _modules()


def test_every_package_is_walked() -> None:
    assert {"armtrack.limits.model", "armtrack.tracker.fitting.arm_fit"} <= set(MODULES)


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name: str) -> None:
    mod = importlib.import_module(name)
    flags = doctest.NORMALIZE_WHITESPACE | doctest.ELLIPSIS
    res = doctest.testmod(mod, optionflags=flags, report=False)
    assert res.failed == 0, f"{name}: {res.failed} of {res.attempted} examples failed (run doctest)"
