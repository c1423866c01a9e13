"""Issue 19, item 5: no simulator in production paths. Nothing under plantfuse_station/,
processing/, calibration/ or the real drivers imports drivers.sim, except the device registry
(plantfuse_station/acquisition/station.py), which maps a config ``kind`` to its class and reaches a
simulated station's world, clock, gauge capture and reference rig. An AST scan, so imports
inside functions count too."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PRODUCTION = ("plantfuse_station", "processing", "calibration", "drivers")
REGISTRY = {"plantfuse_station/acquisition/station.py"}
# the simulator's own tool, `plantfuse sim truth`: it writes a simulated capture's truth for scorers
# (drivers/sim/truth_file.py) and is no part of capture or processing
SIM_TOOLS = {"plantfuse_station/commands/sim.py"}
# the station file model takes its `simulation:` section's model from the simulator, which owns it
# (drivers/sim/settings.py: pydantic models only, no simulator)
SETTINGS = "drivers.sim.settings"
SETTINGS_USERS = {"plantfuse_station/config.py"}


def sim_imports(
    source: str, module: str, is_package: bool = False, allow: str | None = None
) -> list[int]:
    """Line numbers of ``drivers.sim`` imports in ``source`` (the code of ``module``): absolute,
    ``from drivers import sim``, and relative ones resolved against the module's package;
    ``allow``: a drivers.sim module whose imports are not counted."""
    package = module.split(".") if is_package else module.split(".")[:-1]
    found = []
    for node in ast.walk(ast.parse(source)):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            head = ".".join(base + ([node.module] if node.module else []))
            names = [head] + [f"{head}.{a.name}" for a in node.names]
        sim = [n for n in names if n == "drivers.sim" or n.startswith("drivers.sim.")]
        if allow is not None:
            sim = [n for n in sim if n != allow and not n.startswith(allow + ".")]
        if sim:
            found.append(node.lineno)
    return found


@pytest.mark.parametrize(
    "code, module, hits",
    [
        ("import drivers.sim.world", "plantfuse_station.x", 1),
        ("from drivers.sim.timeloop import run", "plantfuse_station.x", 1),
        ("from drivers import sim", "plantfuse_station.x", 1),
        ("def f():\n    from drivers.sim import devices", "processing.x", 1),
        ("from ..sim import devices", "drivers.zaber.stage", 1),
        ("from .sim import world", "drivers", 1),
        ("from . import clock", "drivers.zaber.stage", 0),
        ("from drivers import clock", "plantfuse_station.x", 0),
        ("import drivers.simple", "plantfuse_station.x", 0),
        ("from drivers.sim.settings import SimulationConfig", "plantfuse_station.x", 1),
    ],
)
def test_the_scan_sees_every_form_of_import(code, module, hits) -> None:
    assert len(sim_imports(code, module, is_package=module == "drivers")) == hits


def test_only_the_device_registry_imports_the_simulator() -> None:
    offenders = []
    for top in PRODUCTION:
        for path in sorted((ROOT / top).rglob("*.py")):
            rel = path.relative_to(ROOT)
            if rel.as_posix().startswith("drivers/sim/") or rel.as_posix() in REGISTRY | SIM_TOOLS:
                continue
            module = ".".join(rel.with_suffix("").parts)
            is_pkg = path.name == "__init__.py"
            if is_pkg:
                module = module.rsplit(".__init__", 1)[0]
            allow = SETTINGS if rel.as_posix() in SETTINGS_USERS else None
            offenders += [
                f"{rel}:{n}" for n in sim_imports(path.read_text(), module, is_pkg, allow)
            ]
    assert offenders == [], offenders
    registry = ROOT / "plantfuse_station" / "acquisition" / "station.py"
    assert sim_imports(
        registry.read_text(), "plantfuse_station.acquisition.station"
    )  # the registry reaches the simulator
    tool = ROOT / "plantfuse_station" / "commands" / "sim.py"
    assert sim_imports(
        tool.read_text(), "plantfuse_station.commands.sim"
    )  # the truth command does too
    config = (ROOT / "plantfuse_station" / "config.py").read_text()
    assert sim_imports(config, "plantfuse_station.config")  # the settings model, allowed above
    assert not sim_imports(config, "plantfuse_station.config", allow=SETTINGS)  # and nothing else
