"""The capture plans stay readable: each phase module imports the shared context, never the plans
or the sequence that compose them, and no function in acquisition/ or operation/ outgrows a page."""

from __future__ import annotations

import ast
import shutil
import subprocess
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
        bad = {
            m
            for m in _imports(path)
            if m.startswith(
                (
                    "plantfuse_station.acquisition.plans",
                    "plantfuse_station.acquisition.sequence",
                    "plantfuse_station.operation",
                )
            )
        }
        assert not bad, f"{path.name} imports {bad}"


def test_plans_compose_phases_only():
    mods = _imports(PKG / "acquisition" / "plans.py")
    assert "plantfuse_station.acquisition.sequence" not in mods
    assert "plantfuse_station.acquisition.phases" in mods


def _formatted_copy(paths: list[Path], dest: Path) -> list[Path]:
    """``paths`` copied under ``dest`` and formatted at the project's line length (100), as the
    formatter will leave them; as written when ruff is not installed."""
    out = []
    for p in paths:
        q = dest / p.relative_to(PKG)
        q.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(p, q)
        out.append(q)
    ruff = shutil.which("ruff")
    if ruff:
        subprocess.run(
            [ruff, "format", "-q", "--isolated", "--line-length", "100", str(dest)], check=True
        )
    return out


def long_functions(paths: list[Path], root: Path) -> list[str]:
    long = []
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = (node.end_lineno or node.lineno) - node.lineno + 1
                if n > MAX_LINES:
                    long.append(f"{path.relative_to(root)}:{node.lineno} {node.name} ({n} lines)")
    return long


# every module of the two rooms, and the processing queue the capture and the daemon hand work to
PAGE_MODULES = sorted(
    [
        *(PKG / "acquisition").rglob("*.py"),
        *(PKG / "operation").rglob("*.py"),
        PKG / "recordings" / "processing_queue.py",
    ]
)


def test_no_function_outgrows_a_page(tmp_path):
    assert len(PAGE_MODULES) > 25
    assert long_functions(PAGE_MODULES, PKG) == []
    formatted = _formatted_copy(PAGE_MODULES, tmp_path)
    assert long_functions(formatted, tmp_path) == []


def test_the_page_count_sees_a_long_function(tmp_path):
    path = tmp_path / "long.py"
    path.write_text("async def f():\n" + "    x = 1\n" * MAX_LINES + "\n\ndef g():\n    return 1\n")
    assert long_functions([path], tmp_path) == [f"long.py:1 f ({MAX_LINES + 1} lines)"]
