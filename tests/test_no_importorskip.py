"""Item 8 of issue 19: the suites import the project directly, so an import error fails the run
instead of silently skipping a fault suite."""

from __future__ import annotations

import ast
from pathlib import Path

TESTS = Path(__file__).resolve().parent
PROJECT = ("plantfuse_station", "drivers", "calibration", "processing", "benchmarks", "tests")


def test_no_test_skips_on_an_import_of_the_project() -> None:
    found = []
    for path in sorted(TESTS.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and node.func.attr == "importorskip"
                and node.args
                and isinstance(node.args[0], ast.Constant)
                and str(node.args[0].value).split(".")[0] in PROJECT
            ):
                found.append(f"{path.relative_to(TESTS)}:{node.lineno} {node.args[0].value}")
    assert found == []
