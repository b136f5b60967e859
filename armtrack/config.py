"""Configs as (pydantic) dataclasses, loaded strictly from YAML and saved with every run.

Each config class is a ``pydantic.dataclasses.dataclass`` with ``extra="forbid"``, a default for
every field and a docstring per field. :func:`load_config` reads YAML with ``yaml.safe_load``,
applies dotted overrides (``"fit.max_primitives=24"``), validates types and ranges, and turns any
problem into one :class:`ConfigError` naming the file, the key and the fix. :func:`save_config`
writes the resolved config back (atomically) so a result can be reproduced.

Example:
    >>> from pydantic.dataclasses import dataclass
    >>> @dataclass(config=STRICT)
    ... class Demo:
    ...     k: float = 5.0
    >>> load_config(Demo, {"k": 4}).k
    4.0
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import pydantic
import yaml

from armtrack.errors import InputError
from armtrack.fileio import atomic_write

__all__ = [
    "STRICT",
    "STRICT_FINITE",
    "ConfigError",
    "apply_overrides",
    "config_to_dict",
    "load_config",
    "save_config",
]

T = TypeVar("T")

#: pydantic configuration shared by all config dataclasses: unknown keys are errors.
STRICT = pydantic.ConfigDict(extra="forbid", validate_assignment=True)
#: :data:`STRICT`, and NaN or infinite numbers are errors too (scene, rig and stereo configs).
STRICT_FINITE = pydantic.ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


class ConfigError(InputError):
    """A config file or override that cannot be used; the message names the key and the fix."""


def _read_yaml(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ConfigError(
            f"{path}: config file not found; check the path (or omit --config for defaults)"
        )
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as err:
        raise ConfigError(
            f"{path}: not UTF-8 text ({err.reason} at byte {err.start}); save it as UTF-8"
        ) from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError(
            f"{path}: not valid YAML{where}: {getattr(err, 'problem', err)}"
        ) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(
            f"{path}: expected a mapping of keys to values at the top, got {type(data).__name__}"
        )
    return data


def apply_overrides(data: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """Apply ``key.sub=value`` overrides (values parsed as YAML scalars) to a nested dict copy."""
    out = json.loads(json.dumps(data, default=str))
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected KEY=VALUE, e.g. fit.max_primitives=24")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r}: {p!r} is not a section")
        node[parts[-1]] = yaml.safe_load(raw)
    return out


def _format_errors(err: pydantic.ValidationError, source: str) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        if e["type"] == "extra_forbidden" or e["type"] == "unexpected_keyword_argument":
            lines.append(f"unknown key {loc!r}: remove it or check its spelling")
        elif e["type"] == "value_error":  # our validators: the message names the values
            msg = e["msg"].removeprefix("Value error, ")
            lines.append(msg if loc == "(top level)" else f"{loc}: {msg}")
        else:
            lines.append(f"{loc}: {e['msg']} (got {_short(e.get('input'))})")
    return f"{source}: invalid config — " + "; ".join(lines)


def _short(value: Any, limit: int = 60) -> str:
    """A value for an error message: sections are named by their keys, long reprs cut."""
    if isinstance(value, Mapping):
        keys = ", ".join(map(str, list(value)[:6])) + (", …" if len(value) > 6 else "")
        return f"a mapping with keys {keys}" if value else "an empty mapping"
    if isinstance(value, list | tuple) and len(repr(value)) > limit:
        return f"a list of {len(value)} items"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"


def load_config(
    cls: type[T],
    source: str | Path | Mapping[str, Any] | None = None,
    overrides: Sequence[str] = (),
) -> T:
    """Build config ``cls`` from defaults, a YAML file or mapping, then dotted overrides.

    Raises:
        ConfigError: missing or invalid YAML, unknown keys, wrong types or values.
    """
    if source is None:
        data: dict[str, Any] = {}
        label = "defaults"
    elif isinstance(source, Mapping):
        data, label = dict(source), "config"
    else:
        path = Path(source)
        data, label = _read_yaml(path), str(path)
    data = apply_overrides(data, overrides)
    try:
        return pydantic.TypeAdapter(cls).validate_python(data)
    except pydantic.ValidationError as err:
        raise ConfigError(_format_errors(err, label)) from None


def config_to_dict(cfg: object) -> dict[str, Any]:
    """The config as plain JSON/YAML-friendly data."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))  # type: ignore[call-overload]


def save_config(cfg: object, path: str | Path) -> None:
    """Write the resolved config as YAML (atomically)."""
    with atomic_write(path) as f:
        yaml.safe_dump(config_to_dict(cfg), f, sort_keys=False)
