"""The capture plans stay readable: each phase module imports the shared context, never the plans
or the sequence that compose them, and no function in acquisition/ or operation/ outgrows a page."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "plantfuse_station"
PHASES = sorted((PKG / "acquisition" / "phases").glob("*.py"))
MAX_LINES = 60  # a function a newcomer reads in one look


def _imports(path: Path) -> set[str]:
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


def test_phases_import_the_context_not_the_plans():
    assert len(PHASES) >= 8
    for path in PHASES:
        bad = {m for m in _imports(path) if m.startswith(("plantfuse_station.acquisition.plans",
                                                           "plantfuse_station.acquisition.sequence",
                                                           "plantfuse_station.operation"))}
        assert not bad, f"{path.name} imports {bad}"


def test_plans_compose_phases_only():
    mods = _imports(PKG / "acquisition" / "plans.py")
    assert "plantfuse_station.acquisition.sequence" not in mods
    assert "plantfuse_station.acquisition.phases" in mods


def test_no_function_outgrows_a_page():
    long = []
    for room in ("acquisition", "operation"):
        for path in sorted((PKG / room).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    n = (node.end_lineno or node.lineno) - node.lineno + 1
                    if n > MAX_LINES:
                        long.append(f"{path.relative_to(PKG)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, long
