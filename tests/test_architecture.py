"""The shape of the code: no import cycles, limits standalone, packaging matches the folders,
modules of a few hundred lines. Read from the source (ast), so these run in well under a second
except the fresh-interpreter check."""

from __future__ import annotations

import ast
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: Import-name root → folder (pyproject's package-dir).
ROOTS = {"armtrack": REPO / "armtrack", "armtrack.limits": REPO / "limits",
         "armtrack.tracker": REPO / "tracker"}  # fmt: skip
MAX_LINES = 600


def _modules() -> dict[str, Path]:
    """Every module of the three roots: dotted name → file."""
    out: dict[str, Path] = {}
    for root, folder in ROOTS.items():
        for f in folder.rglob("*.py"):
            rel = f.relative_to(folder).with_suffix("").parts
            if rel[-1] == "__init__":
                rel = rel[:-1]
            out[".".join((root, *rel))] = f
    return out


MODULES = _modules()


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _imports(name: str, path: Path) -> set[str]:
    """The armtrack modules ``name`` imports anywhere (functions too), except under
    ``if TYPE_CHECKING:``."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    is_pkg = path.name == "__init__.py"
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            subs = {f"{mod}.{a.name}" for a in node.names} & MODULES.keys()
            found.update(subs)  # `from pkg import submodule` depends on the submodule
            if len(subs) < len(node.names):
                found.add(mod)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return {m for m in found if m in MODULES and m != name}


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def strong(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in sorted(graph):
        if v not in index:
            strong(v)
    return out


def test_cycle_finder_finds_a_cycle() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_module_graph_is_read() -> None:
    assert "armtrack.limits.rotations" in GRAPH["armtrack.limits.frames"]
    assert "armtrack.config" in GRAPH["armtrack.tracker.synthetic.scene"]


def test_no_import_cycles() -> None:
    cycles = _cycles(GRAPH)
    assert not cycles, "import cycles (modules that import each other, directly or not): " + (
        "; ".join(" <-> ".join(c) for c in cycles)
    )


def test_limits_imports_nothing_of_tracker_in_source() -> None:
    bad = {
        m: sorted(i for i in deps if i.startswith("armtrack.tracker") or i == "armtrack.cli")
        for m, deps in GRAPH.items()
        if m.startswith("armtrack.limits")
    }
    assert not {m: d for m, d in bad.items() if d}


def test_limits_loads_without_tracker_opencv_or_open3d() -> None:
    """Importing every limits module (and the shared infrastructure) in a fresh interpreter
    leaves no armtrack.tracker, cv2 or open3d module loaded."""
    infra = [
        m for m in MODULES if m.count(".") == 1 and m not in ("armtrack.limits", "armtrack.tracker")
    ]
    names = sorted(m for m in MODULES if m.startswith("armtrack.limits")) + sorted(
        m for m in infra if m not in ("armtrack.cli", "armtrack.cli_support")
    )
    code = (
        "import importlib, sys\n"
        f"for m in {names!r}:\n"
        "    importlib.import_module(m)\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('cv2', 'open3d')"
        " or m.startswith('armtrack.tracker'))\n"
        "print(' '.join(bad))\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd="/"
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip() == "", f"loaded by armtrack.limits: {res.stdout.strip()}"


def test_pyproject_lists_every_package_folder() -> None:
    cfg = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]
    listed = set(cfg["packages"])
    folders = {"armtrack.configs"} | {m for m, p in MODULES.items() if p.name == "__init__.py"}
    assert listed == folders, (
        f"pyproject.toml [tool.setuptools] packages: missing {sorted(folders - listed)}, "
        f"stale {sorted(listed - folders)}"
    )
    dirs = cfg["package-dir"]
    for name, folder in dirs.items():
        assert (REPO / folder).is_dir(), f"package-dir {name} -> {folder}: no such folder"


@pytest.mark.parametrize("name", sorted(MODULES))
def test_modules_are_a_few_hundred_lines(name: str) -> None:
    """Split before ~600 lines, or say at the top why not (a ``# size:`` comment)."""
    text = MODULES[name].read_text(encoding="utf-8")
    n = text.count("\n")
    if n > MAX_LINES:
        head = "\n".join(text.splitlines()[:40])
        assert "# size:" in head, (
            f"{MODULES[name].relative_to(REPO)} has {n} lines (> {MAX_LINES}): split it by "
            "concern, or state the reason in a '# size: …' comment near its top"
        )
