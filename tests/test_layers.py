"""The layer rule the README states: `companion/core` (pure maths) imports no I/O, each layer imports only the
layers below it (core -> io, perception -> app -> cli; the offline tools beside app), and `companion` never
imports `sitl`. Read from the source (every import statement, lazy ones inside functions included), so a new
upward import fails here, naming the module and the line."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: layer of each part of the package; a module may import its own layer and the ones with a lower number
LAYERS = {
    "errors": 0,  # the root exception, below everything
    "progress": 0,  # the progress-bar helper (tqdm), below everything
    "core": 1,
    "io": 2,
    "perception": 2,
    "app": 3,
    "reporting": 3,  # the offline tools (report, compare): beside app
    "tools": 3,  # the other offline tools (the graph benchmark): beside app
    "cli": 4,
}
#: the package's __init__ (version, the shipped paths) sits with errors
ROOT_LAYER = 0

#: upward imports known today, each with the issue that removes it; nothing may be added here without one
KNOWN_UPWARD: set[tuple[str, str]] = set()

#: libraries that do I/O (network, autopilot, logs, the network's runtime, processes): none in companion/core
IO_LIBRARIES = {"asyncio", "socket", "mavsdk", "pymavlink", "mcap", "mcap_protobuf", "torch", "onnxruntime"}
IO_LIBRARIES |= {"subprocess", "threading", "multiprocessing", "selectors", "http", "urllib", "requests"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> list[tuple[str, int]]:
    return _imports_of(path.read_text(encoding="utf-8"), _module_name(path), path.name == "__init__.py")


def _imports_of(text: str, module: str, is_package: bool) -> list[tuple[str, int]]:
    """(absolute module imported, line) for every import in ``text`` of ``module``, relative ones resolved."""
    package = module.split(".") if is_package else module.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(text, module)):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            out.append((".".join([*base, *([node.module] if node.module else [])]), node.lineno))
    return out


def _layer(module: str) -> int | None:
    parts = module.split(".")
    if parts[0] != "companion":
        return None
    if len(parts) == 1:
        return ROOT_LAYER
    assert parts[1] in LAYERS, f"{module}: a part of companion with no layer; add it to LAYERS in this test"
    return LAYERS[parts[1]]


SOURCES = sorted((ROOT / "companion").rglob("*.py"))


def test_every_part_of_the_package_has_a_layer() -> None:
    parts = {p.relative_to(ROOT / "companion").parts[0].removesuffix(".py") for p in SOURCES}
    assert parts - {"__init__"} <= set(LAYERS), sorted(parts - set(LAYERS) - {"__init__"})


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_point_down_only(path: Path) -> None:
    me = _module_name(path)
    my_layer = _layer(me)
    assert my_layer is not None
    for target, line in _imports(path):
        where = f"{path.relative_to(ROOT)}:{line}"
        top = target.split(".")[0]
        assert top != "sitl", f"{where}: companion imports the simulator ({target})"
        if my_layer == LAYERS["core"]:
            assert top not in IO_LIBRARIES, f"{where}: companion/core is pure maths but imports {target}"
        their_layer = _layer(target)
        if their_layer is None or their_layer <= my_layer:
            continue
        known = any(me == a and (target == b or target.startswith(b + ".")) for a, b in KNOWN_UPWARD)
        assert known, f"{where}: {me} (layer {my_layer}) imports {target} (layer {their_layer}), a higher layer"


def test_the_rule_catches_an_upward_import() -> None:
    """The parser sees absolute, relative and lazy imports (so the test above can fail)."""
    text = "from ..app import pipeline\nfrom . import frames\ndef f():\n    import companion.cli.main\n"
    mods = [m for m, _ in _imports_of(text, "companion.core.search", is_package=False)]
    assert mods == ["companion.app", "companion.core", "companion.cli.main"]
    assert [_layer(m) for m in mods] == [LAYERS["app"], LAYERS["core"], LAYERS["cli"]]
