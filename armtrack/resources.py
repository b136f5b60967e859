"""Where armtrack finds its own files: package data first, the checkout's folders second.

Default configs (``configs/``: rigs, bodies, tracking, experiments, the bundled subject and the
built-in marker sets) ship inside the package as ``armtrack.configs``, so a plain (non-editable)
install finds them. Relative paths in user files are resolved by :func:`resolve_path`: beside
the file that names them, then the working directory, then the checkout (for ``sample_scenes/``,
when running from one), then the package's ``configs/`` for paths that start with ``configs/``.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Iterable
from pathlib import Path

from armtrack.config import ConfigError

__all__ = [
    "CONFIGS",
    "checkout_root",
    "config_file",
    "default_path",
    "package_dirs",
    "portable",
    "resolve_path",
]

_PKG = Path(__file__).resolve().parent


def _package_dir(name: str) -> Path:
    spec = importlib.util.find_spec(name)
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError(f"armtrack is installed without its package {name!r}; reinstall it")
    return Path(next(iter(spec.submodule_search_locations))).resolve()


#: The folder of the default configs (``armtrack.configs``: the checkout's ``configs/`` in an
#: editable install, the installed copy otherwise).
CONFIGS = _package_dir("armtrack.configs")


def package_dirs() -> dict[str, Path]:
    """The source folders of ``armtrack.limits`` and ``armtrack.tracker`` (for code hashes)."""
    return {name: _package_dir(f"armtrack.{name}") for name in ("limits", "tracker")}


def checkout_root() -> Path | None:
    """The repository root when armtrack runs from a checkout (it holds ``pyproject.toml``
    beside ``configs/``), else ``None`` (a wheel install)."""
    root = CONFIGS.parent
    return root if (root / "pyproject.toml").is_file() else None


def config_file(relative: str) -> Path:
    """A bundled config by its path under ``configs/`` (``"track/default.yaml"``)."""
    p = CONFIGS / relative
    if not p.is_file():
        raise ConfigError(f"configs/{relative}: no such bundled config (look in {CONFIGS})")
    return p


def _candidates(p: Path, bases: Iterable[Path]) -> list[Path]:
    if p.is_absolute():
        return [p]
    tried = [b / p for b in bases]
    tried.append(Path.cwd() / p)
    root = checkout_root()
    if root is not None:
        tried.append(root / p)
    if p.parts and p.parts[0] == "configs":
        tried.append(CONFIGS.joinpath(*p.parts[1:]))
    out: list[Path] = []
    for t in tried:
        if t not in out:
            out.append(t)
    return out


def resolve_path(
    path: str | Path, what: str, bases: Iterable[Path] = (), *, folder: bool = False
) -> Path:
    """Resolve ``path`` (a file, or a folder if ``folder``) as the module docstring says.

    Args:
        path: as written in a config (``~`` is expanded).
        what: the key that named it, for the error (``"scene.yaml: rig"``).
        bases: folders to try first, in order (usually the naming file's folder).

    Raises:
        ConfigError: nothing exists at any candidate; the message lists them.
    """
    p = Path(path).expanduser()
    tried = _candidates(p, bases)
    for t in tried:
        if t.is_dir() if folder else t.is_file():
            return t.resolve()
    kind = "folder" if folder else "file"
    raise ConfigError(
        f"{what}: {kind} {str(path)!r} not found (tried {', '.join(str(t) for t in tried)}); "
        "give a path relative to the file that names it, or an absolute one"
    )


def portable(path: Path) -> str:
    """``path`` relative to the checkout (or to the bundled configs, as ``configs/…``) when it
    lies inside one of them, else absolute: what run records store so they compare across
    machines."""
    path = path.resolve()
    root = checkout_root()
    if root is not None:
        try:
            return path.relative_to(root).as_posix()
        except ValueError:
            pass
    try:
        return "configs/" + path.relative_to(CONFIGS).as_posix()
    except ValueError:
        return str(path)


def default_path(relative: str) -> Path:
    """A default input or output path of the CLI (``sample_scenes/…``, ``results/…``): under
    the checkout when running from one, else under the working directory."""
    return (checkout_root() or Path.cwd()) / relative
