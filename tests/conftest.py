"""Shared fixtures. Tests run on virtual time (drivers.sim.timeloop.run) and small sim configs."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

# station locks, sockets and status copies go to this session's own runtime folder: a test run
# never meets (nor blocks) a daemon or another test run on the same machine
os.environ["XDG_RUNTIME_DIR"] = tempfile.mkdtemp(prefix="pf-run-")

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
TEST_CONFIGS = Path(__file__).resolve().parent / "configs"


@pytest.fixture
def pushbroom_cfg():
    from plantfuse_station.config import load_station

    return load_station(CONFIGS / "pushbroom.sim.yaml")


@pytest.fixture
def snapshot_cfg():
    from plantfuse_station.config import load_station

    return load_station(CONFIGS / "snapshot.sim.yaml")
