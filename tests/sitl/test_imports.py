"""No import circles inside ``sitl``: the modules of ``sitl/*.py`` form an acyclic import graph. Every import
statement counts (top-level, lazy ones inside functions, and ``if TYPE_CHECKING:`` ones), so two modules that
import each other fail here, naming the circle. Records both sides need go into a module below both (as
:mod:`sitl.mavlink_records` does for the mock autopilot and the emulated EKF2)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SITL = ROOT / "sitl"

#: import edges (importer, imported) known today that close a circle, each with why it is still there; nothing
#: may be added here without an issue that removes it.
#: - session_record -> offline: a type-only import (TYPE_CHECKING) of ``FlightRecord``; it goes when
#:   ``FlightRecord`` moves out of sitl/offline.py (issue 24, "Layout").
KNOWN_CIRCLE_EDGES: set[tuple[str, str]] = {("session_record", "offline")}


def _sitl_imports(text: str, modules: set[str]) -> set[str]:
    """The ``sitl`` modules (by stem) one module's source imports, absolute and relative imports alike."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[1] for a in node.names if a.name.startswith("sitl.")}
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level:
                mod = f"sitl.{mod}" if mod else "sitl"
            if mod == "sitl":  # from sitl import x (x a module) / from . import x
                out |= {a.name for a in node.names if a.name in modules}
            elif mod.startswith("sitl."):
                out.add(mod.split(".")[1])
    return out


def _graph(sources: dict[str, str]) -> dict[str, set[str]]:
    modules = set(sources)
    return {m: _sitl_imports(text, modules) & modules - {m} for m, text in sources.items()}


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import circles (strongly connected components of more than one module), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def _sources() -> dict[str, str]:
    return {p.stem: p.read_text(encoding="utf-8") for p in sorted(SITL.glob("*.py"))}


def test_sitl_modules_do_not_import_each_other() -> None:
    graph = _graph(_sources())
    for a, b in KNOWN_CIRCLE_EDGES:
        graph[a].discard(b)
    circles = _circles(graph)
    assert not circles, "sitl modules that import each other (directly or round a circle): " + "; ".join(
        " <-> ".join(c) + " (" + ", ".join(f"{a} imports {b}" for a in c for b in sorted(graph[a]) if b in c) + ")"
        for c in circles
    )


def test_known_circle_edges_still_exist() -> None:
    """An entry of KNOWN_CIRCLE_EDGES whose import is gone is removed from it (so the list only shrinks)."""
    graph = _graph(_sources())
    assert {(a, b) for a, b in KNOWN_CIRCLE_EDGES if b not in graph.get(a, set())} == set()


def test_the_rule_catches_a_circle() -> None:
    """The old mock_autopilot <-> ekf_fusion circle (a TYPE_CHECKING import one way, a runtime one the other),
    a relative import and a three-module circle all count."""
    mutual = {
        "mock_autopilot": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from sitl.ekf_fusion import X\n",
        "ekf_fusion": "from sitl.mock_autopilot import VehicleState\n",
        "mavlink_records": "import math\n",
    }
    assert _circles(_graph(mutual)) == [["ekf_fusion", "mock_autopilot"]]
    ring = {"a": "from . import b\n", "b": "def f():\n    import sitl.c\n", "c": "from .a import x\n", "d": ""}
    assert _circles(_graph(ring)) == [["a", "b", "c"]]
    fixed = {**mutual, "ekf_fusion": "from sitl.mavlink_records import VehicleState\n"}
    assert _circles(_graph(fixed)) == []
