"""The quick subset stays quick: every test module that takes a capture, runs a daemon, drives the
vendor SDK emulation or a browser is marked slow (tests/conftest.py SLOW), and every entry there
names a test that exists."""

from __future__ import annotations

import ast
from pathlib import Path

from tests.conftest import SLOW

TESTS = Path(__file__).resolve().parent
HEAVY_NAMES = {
    "capture_async",
    "run_capture",
    "Daemon",
    "DaemonThread",
    "webdriver",
    "DeviceCheck",
    "cached_capture",
    "build_capture",
}
HEAVY_STRINGS = (".emulated.yaml", "chromium")


def _heavy(tree: ast.AST, text: str) -> list[str]:
    used = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
    used |= {
        a.asname or a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names
    }
    return sorted(HEAVY_NAMES & used) + [s for s in HEAVY_STRINGS if s in text]


def test_every_module_that_captures_is_slow() -> None:
    quick_but_heavy = []
    for path in sorted(TESTS.glob("test_*.py")):
        text = path.read_text()
        signs = _heavy(ast.parse(text), text)
        if signs and path.name not in SLOW and path.name not in QUICK_WITH_SMALL_STATIONS:
            quick_but_heavy.append(f"{path.name}: {', '.join(signs)}")
    assert quick_but_heavy == [], (
        "mark these slow in tests/conftest.py SLOW (or list why they stay quick)"
    )


# modules that use those names on tiny stations for a few seconds, kept in the quick subset on purpose
QUICK_WITH_SMALL_STATIONS = {
    "test_devices_verdicts.py": "device checks of the 64-pixel daemon station (~5 s each)",
    "test_monitor_alerts.py": "its one daemon capture is marked slow by name",
    "test_heads_capture.py": "its captures of the tiny two-head station are marked slow by name",
    "test_truth_apart.py": "its one processed capture is marked slow by name",
    "test_slow_marks.py": "names the heavy calls, calls none",
    "test_messages.py": "serves a Daemon's control socket only (no devices, no capture; ~1 s a test)",
}


def test_every_slow_entry_names_an_existing_test() -> None:
    for entry in SLOW:
        module, _, test = entry.partition("::")
        path = TESTS / module
        assert path.exists(), f"SLOW lists {module}, which does not exist"
        if test:
            names = {
                n.name
                for n in ast.walk(ast.parse(path.read_text()))
                if isinstance(n, ast.FunctionDef)
            }
            assert test in names, f"SLOW lists {entry}: no such test"
