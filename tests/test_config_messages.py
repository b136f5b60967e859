"""armtrack.config's messages stay one short line: the key, the value, the fix."""

from __future__ import annotations

import dataclasses

import pytest
from pydantic.dataclasses import dataclass

from armtrack.config import STRICT, ConfigError, load_config


@dataclass(config=STRICT)
class _Inner:
    a: int = 1
    b: float = 2.0


@dataclass(config=STRICT)
class _Outer:
    inner: _Inner = dataclasses.field(default_factory=_Inner)
    name: str = "x"


def test_a_section_of_the_wrong_type_is_named_by_its_keys_not_dumped() -> None:
    big = {f"key{i}": list(range(50)) for i in range(20)}
    with pytest.raises(ConfigError) as info:
        load_config(_Outer, {"name": big})
    msg = str(info.value)
    assert "name:" in msg and "a mapping with keys key0" in msg
    assert len(msg) < 200, msg


def test_a_long_value_is_cut() -> None:
    with pytest.raises(ConfigError) as info:
        load_config(_Outer, {"inner": {"a": "x" * 500}})
    msg = str(info.value)
    assert "inner.a" in msg and "…" in msg and len(msg) < 200, msg


def test_unknown_keys_name_the_key() -> None:
    with pytest.raises(ConfigError, match=r"unknown key 'inner\.c'"):
        load_config(_Outer, {"inner": {"c": 1}})
