"""Fill a frozen config dataclass from a TOML table, field by field, with one-line errors naming the key.

Supported field types: ``bool``, ``int``, ``float``, ``str``, ``Path``, Enum subclasses (by value),
``tuple[float, ...]``/``tuple[int, ...]`` (from TOML arrays) and nested dataclasses (sub-tables).
Unknown keys are refused, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import enum
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from companion.errors import ConfigError, ValidationError
from companion.io.tomlfile import Table

T = TypeVar("T")


def parse_dataclass(cls: type[T], table: Table, base_dir: Path | None = None) -> T:
    """Build ``cls`` from ``table``: missing keys keep the dataclass defaults."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls} is not a dataclass")
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if not f.init or not table.has(f.name):
            continue
        kwargs[f.name] = _convert(hints[f.name], table, f.name, base_dir)
    table.check_unknown()
    try:
        return cls(**kwargs)
    except ConfigError as exc:  # a dataclass's own check: name the file unless it already does
        if str(exc).startswith(table.source):
            raise
        raise ConfigError(f"{table.source}: [{table.section or 'root'}] {exc}") from None
    except (ValidationError, ValueError, TypeError) as exc:
        raise ConfigError(f"{table.source}: [{table.section or 'root'}] {exc}") from None


def _convert(tp: Any, table: Table, name: str, base_dir: Path | None) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        non_none = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(non_none) == 1:
            if non_none[0] is not str and table.is_none(name):
                return None
            return _convert(non_none[0], table, name, base_dir)
    if tp is bool:
        return table.get(name, bool)
    if tp is int:
        return table.integer(name)
    if tp is float:
        return table.number(name)
    if tp is str:
        return table.get(name, str)
    if tp is Path:
        p = Path(table.get(name, str))
        return p if p.is_absolute() or base_dir is None else base_dir / p
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        raw = table.get(name, str)
        try:
            return tp(raw)
        except ValueError:
            allowed = ", ".join(str(m.value) for m in tp)
            raise table.error(name, f"must be one of {allowed}, got {raw!r}") from None
    if origin is tuple:
        args = typing.get_args(tp)
        items = table.get(name, list)
        elem = args[0] if args else float
        n = None if (len(args) == 2 and args[1] is Ellipsis) or not args else len(args)
        if n is not None and len(items) != n:
            raise table.error(name, f"expected {n} values, got {len(items)}")
        if elem in (int, float) and not all(isinstance(x, int | float) and not isinstance(x, bool) for x in items):
            raise table.error(name, f"expected numbers, got {items!r}")
        return tuple(elem(x) for x in items)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return parse_dataclass(tp, table.sub(name), base_dir)
    raise table.error(name, f"unsupported config field type {tp!r}")
