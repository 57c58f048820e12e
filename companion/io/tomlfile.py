"""Reading TOML files and typed tables with one-line errors naming the file and key."""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from companion.errors import ConfigError


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; missing or invalid files raise ConfigError naming the file."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{p}: file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: invalid TOML: {exc}") from None
    except UnicodeDecodeError as exc:  # TOML is UTF-8 text; a binary file or another encoding lands here
        raise ConfigError(f"{p}: not a TOML text file (not UTF-8: byte 0x{exc.object[exc.start]:02x} at offset "
                          f"{exc.start})") from None
    except RecursionError:
        raise ConfigError(f"{p}: invalid TOML: arrays or tables nested too deeply") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror}") from None


class Table:
    """A TOML table with typed accessors; errors name ``file: section.key``; unknown keys are refused."""

    def __init__(self, data: Mapping[str, Any], source: str, prefix: str = "") -> None:
        self._data = dict(data)
        self._source = source
        self._prefix = prefix
        self._used: set[str] = set()

    @property
    def source(self) -> str:
        """The file this table came from."""
        return self._source

    @property
    def section(self) -> str:
        """Dotted name of this table (empty for the file's root)."""
        return self._prefix.rstrip(".")

    def key(self, name: str) -> str:
        return f"{self._prefix}{name}"

    def error(self, name: str, msg: str) -> ConfigError:
        return ConfigError(f"{self._source}: {self.key(name)}: {msg}")

    def has(self, name: str) -> bool:
        return name in self._data

    def is_none(self, name: str) -> bool:
        """Whether ``name`` is set to the string ``"none"`` (TOML has no null): an optional setting switched off."""
        if self._data.get(name) == "none":
            self._used.add(name)
            return True
        return False

    def get(self, name: str, kind: type | tuple[type, ...], default: Any = ...) -> Any:
        self._used.add(name)
        if name not in self._data:
            if default is ...:
                raise self.error(name, "missing")
            return default
        v = self._data[name]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if float in kinds and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if isinstance(v, bool) and bool not in kinds:
            raise self.error(name, f"expected {_names(kinds)}, got {v!r}")
        if not isinstance(v, kinds):
            raise self.error(name, f"expected {_names(kinds)}, got {type(v).__name__} {v!r}")
        return v

    def number(self, name: str, default: Any = ..., lo: float | None = None, hi: float | None = None) -> float:
        v = float(self.get(name, (int, float), default))
        if v != v or v in (float("inf"), float("-inf")):
            raise self.error(name, f"must be finite, got {v}")
        if lo is not None and v < lo:
            raise self.error(name, f"must be >= {lo}, got {v}")
        if hi is not None and v > hi:
            raise self.error(name, f"must be <= {hi}, got {v}")
        return v

    def integer(self, name: str, default: Any = ..., lo: int | None = None, hi: int | None = None) -> int:
        v = self.get(name, int, default)
        if lo is not None and v < lo:
            raise self.error(name, f"must be >= {lo}, got {v}")
        if hi is not None and v > hi:
            raise self.error(name, f"must be <= {hi}, got {v}")
        return int(v)

    def vector(self, name: str, n: int, default: Any = ...) -> tuple[float, ...]:
        v = self.get(name, (list, tuple), default)
        if len(v) != n or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v):
            raise self.error(name, f"expected a list of {n} numbers, got {v!r}")
        out = tuple(float(x) for x in v)
        if not all(x == x and abs(x) != float("inf") for x in out):
            raise self.error(name, f"must be finite, got {v!r}")
        return out

    def sub(self, name: str, required: bool = False) -> Table:
        self._used.add(name)
        if name not in self._data:
            if required:
                raise self.error(name, "missing table")
            return Table({}, self._source, f"{self.key(name)}.")
        v = self._data[name]
        if not isinstance(v, dict):
            raise self.error(name, f"expected a table, got {type(v).__name__}")
        return Table(v, self._source, f"{self.key(name)}.")

    def keys(self) -> list[str]:
        return list(self._data)

    def split(self, names: set[str]) -> tuple[Table, Table]:
        """(the keys in ``names``, the rest) as two tables with this table's source and prefix."""
        self._used.update(self._data)
        inside = {k: v for k, v in self._data.items() if k in names}
        rest = {k: v for k, v in self._data.items() if k not in names}
        return Table(inside, self._source, self._prefix), Table(rest, self._source, self._prefix)

    def check_unknown(self) -> None:
        unknown = sorted(set(self._data) - self._used)
        if unknown:
            raise self.error(unknown[0], "unknown key")


def _names(kinds: tuple[type, ...]) -> str:
    return " or ".join(k.__name__ for k in kinds)
