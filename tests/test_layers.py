"""The rooms keep their order: every production module imports only from its own room or the rooms
below it, and no module reaches for another module's private name.

The order, bottom up (DESIGN.md, "Layers and plans"):

    drivers (drivers/sim included) < processing < calibration < station basics < stages
    < recordings < acquisition < operation < monitor < commands

"Station basics" are the top-level modules of ``plantfuse_station``, bottom up: the small helpers
every room uses (``runtime``, ``exit_codes``, ``logs``, ``progress``, ``plant_ids``, and any new
top-level module until it is placed here), the station file model (``config.py`` with
``monitor_config.py``), the measured geometry file (``geometry.py``). ``cli.py`` dispatches to the
commands and sits with them.

Every import counts: module level, inside functions and under ``TYPE_CHECKING``, since a deferred
or type-only import is still an arrow a reader has to follow.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("drivers", "processing", "calibration", "plantfuse_station")

# bottom up; a module belongs to the room of its longest matching prefix (so a new top-level module
# of plantfuse_station starts in the lowest of its rooms, the helpers)
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("drivers", ("drivers",)),
    ("processing", ("processing",)),
    ("calibration", ("calibration",)),
    (
        "helpers",
        (
            "plantfuse_station",
            "plantfuse_station.runtime",
            "plantfuse_station.exit_codes",
            "plantfuse_station.logs",
            "plantfuse_station.progress",
            "plantfuse_station.plant_ids",
        ),
    ),
    ("config", ("plantfuse_station.config", "plantfuse_station.monitor_config")),
    ("geometry", ("plantfuse_station.geometry",)),
    ("stages", ("plantfuse_station.stages",)),
    ("recordings", ("plantfuse_station.recordings",)),
    ("acquisition", ("plantfuse_station.acquisition",)),
    ("operation", ("plantfuse_station.operation",)),
    ("monitor", ("plantfuse_station.monitor",)),
    ("commands", ("plantfuse_station.commands", "plantfuse_station.cli")),
]
RANK = {name: i for i, (name, _) in enumerate(LAYERS)}


def room_of(module: str) -> str | None:
    """The room a dotted module name belongs to (None: not one of ours)."""
    best: tuple[int, str] | None = None
    for name, prefixes in LAYERS:
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and (best is None or len(p) > best[0]):
                best = (len(p), name)
    return best[1] if best else None


def production_modules() -> dict[str, Path]:
    out: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = production_modules()


@dataclass(frozen=True)
class Arrow:
    source: str  # importing module
    line: int
    target: str  # imported module (a submodule when ``from pkg import sub`` names one)
    name: str | None  # the name imported from it (None for ``import x``)

    def __str__(self) -> str:
        what = f"{self.target}.{self.name}" if self.name else self.target
        return f"{self.source}:{self.line} -> {what}"


def _absolute(source: str, is_pkg: bool, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = source.split(".")
    base = base if is_pkg else base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def arrows_of(source: str, text: str | None = None, is_pkg: bool | None = None) -> list[Arrow]:
    """Every import of module ``source`` (its file, or ``text``), wherever it stands in the file."""
    path = MODULES.get(source)
    if text is None:
        assert path is not None
        text = path.read_text()
    if is_pkg is None:
        is_pkg = path is not None and path.name == "__init__.py"
    out: list[Arrow] = []
    for node in ast.walk(ast.parse(text, str(path or source))):
        if isinstance(node, ast.Import):
            out.extend(Arrow(source, node.lineno, a.name, None) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            mod = _absolute(source, is_pkg, node)
            for a in node.names:
                sub = f"{mod}.{a.name}"
                if sub in MODULES:
                    out.append(Arrow(source, node.lineno, sub, None))
                else:
                    out.append(Arrow(source, node.lineno, mod, a.name))
    return out


ALL_ARROWS = [a for m in MODULES for a in arrows_of(m)]


def upward_arrows(arrows: list[Arrow]) -> list[str]:
    bad = []
    for a in arrows:
        src, dst = room_of(a.source), room_of(a.target)
        if src is None or dst is None:
            continue
        if RANK[dst] > RANK[src]:
            bad.append(f"{a}  ({src} imports {dst})")
    return bad


def private_imports(arrows: list[Arrow]) -> list[str]:
    bad = []
    for a in arrows:
        if room_of(a.target) is None or a.target == a.source:
            continue
        if a.name is not None and a.name.startswith("_") and not a.name.startswith("__"):
            bad.append(str(a))
        elif a.name is None and any(
            p.startswith("_") and not p.startswith("__") for p in a.target.split(".")
        ):
            bad.append(str(a))
    return bad


def test_every_module_has_a_room():
    assert len(MODULES) > 150
    assert [m for m in MODULES if room_of(m) is None] == []


PROBE = """
from typing import TYPE_CHECKING
from plantfuse_station.stages.contracts import CaptureInputs
from . import phases
if TYPE_CHECKING:
    from plantfuse_station.monitor import web
def f():
    from ..operation.daemon import Daemon
    import plantfuse_station.commands.run
    from .station import _kinds
"""


def test_the_walk_sees_every_kind_of_import():
    """Module level, relative, in a function and under TYPE_CHECKING: each is an arrow, and the
    upward and private ones are reported."""
    arrows = arrows_of("plantfuse_station.acquisition.probe", PROBE, is_pkg=False)
    assert {a.target for a in arrows} >= {
        "plantfuse_station.stages.contracts",
        "plantfuse_station.acquisition.phases",
        "plantfuse_station.monitor.web",
        "plantfuse_station.operation.daemon",
        "plantfuse_station.commands.run",
        "plantfuse_station.acquisition.station",
    }
    up = upward_arrows(arrows)
    assert len(up) == 3 and all(
        ("monitor" in u or "operation" in u or "commands" in u) for u in up
    ), up
    assert private_imports(arrows) == [
        "plantfuse_station.acquisition.probe:10 -> plantfuse_station.acquisition.station._kinds"
    ]


@pytest.mark.parametrize(
    "module, room",
    [
        ("drivers.sim.world", "drivers"),
        ("plantfuse_station.config", "config"),
        ("plantfuse_station.stages.fusion", "stages"),
        ("plantfuse_station.cli", "commands"),
        ("plantfuse_station", "helpers"),
        ("numpy", None),
    ],
)
def test_rooms(module, room):
    assert room_of(module) == room


def test_no_upward_import():
    bad = upward_arrows(ALL_ARROWS)
    assert not bad, f"{len(bad)} imports from a higher room:\n" + "\n".join(bad)


def test_no_private_name_across_modules():
    bad = private_imports(ALL_ARROWS)
    assert not bad, f"{len(bad)} private names imported from another module:\n" + "\n".join(bad)


def test_simulator_imports_nothing_from_the_application():
    bad = [
        str(a)
        for a in ALL_ARROWS
        if a.source.startswith("drivers.sim") and a.target.startswith("plantfuse_station")
    ]
    assert not bad, bad


def import_circles(arrows: list[Arrow]) -> list[list[str]]:
    """The module circles of ``arrows`` (every import counted): strongly connected components of
    more than one module (Tarjan's algorithm, iterative)."""
    graph: dict[str, set[str]] = {}
    for a in arrows:
        if a.target in MODULES and a.target != a.source:
            graph.setdefault(a.source, set()).add(a.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph.get(root, ()))))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    m = stack.pop()
                    on_stack.discard(m)
                    comp.append(m)
                    if m == node:
                        break
                if len(comp) > 1:
                    circles.append(sorted(comp))
    return circles


def test_the_circle_finder_finds_a_type_only_circle():
    arrows = [
        Arrow(
            "plantfuse_station.operation.daemon", 1, "plantfuse_station.operation.observer", None
        ),
        Arrow(
            "plantfuse_station.operation.observer",
            5,
            "plantfuse_station.operation.daemon",
            "Daemon",
        ),
        Arrow("plantfuse_station.operation.daemon", 2, "plantfuse_station.config", None),
    ]
    assert import_circles(arrows) == [
        ["plantfuse_station.operation.daemon", "plantfuse_station.operation.observer"]
    ]


def test_no_import_circle():
    """No module reaches itself through imports, type-only and deferred ones included."""
    assert import_circles(ALL_ARROWS) == []
