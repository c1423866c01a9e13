"""Plant ids are checked against a documented pattern and refused with it named, never
rewritten; --no-process reserves disk for the acquisition only; a daemon writes every capture
into its own output root."""

from __future__ import annotations

import shutil
import os
import subprocess
import sys
from collections import namedtuple
from pathlib import Path

import pytest
import yaml

from plantfuse_station.acquisition.disk_reserve import reserve_bytes
from plantfuse_station.acquisition.preflight import (
    check_disk,
    estimate_capture_bytes,
    estimate_processing_bytes,
)
from plantfuse_station.config import ConfigError, load_station
from plantfuse_station.plant_ids import PLANT_ID_PATTERN, check_plant_id, plant_id_problem

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = Path(__file__).parent / "configs"
Usage = namedtuple("Usage", "total used free")


def _with_stages(stages: list[str]):
    cfg = load_station(CONFIGS / "daemon_pushbroom.yaml")
    return cfg.model_copy(
        update={"processing": cfg.processing.model_copy(update={"stages": stages})}
    )


@pytest.mark.parametrize("good", ["A-01", "bench.A_03", "p", "x" * 64, "2026-plant-7"])
def test_valid_ids_pass_unchanged(good):
    assert plant_id_problem(good) == "" and check_plant_id(good) == good


@pytest.mark.parametrize(
    "bad, why",
    [
        ("bad plant/01", "' ' at offset 3"),
        ("../../etc", "starts with '.'"),
        ("a/b", "'/' at offset 1"),
        ("", "empty"),
        ("x" * 65, "65 characters"),
        ("-p", "starts with '-'"),
        ("pl\u00e4nt", "'\u00e4' at offset 2"),
    ],
)
def test_invalid_ids_are_refused_with_the_pattern(bad, why):
    problem = plant_id_problem(bad)
    assert why in problem and PLANT_ID_PATTERN in problem
    with pytest.raises(ValueError, match="a plant id matches"):
        check_plant_id(bad)


def test_cli_refuses_a_bad_plant_id_before_anything(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "plantfuse_station.cli",
            "capture",
            "--config",
            str(ROOT / "configs" / "pushbroom.sim.yaml"),
            "--plant",
            "bad plant/01",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # this checkout, wherever it is installed
    assert r.returncode == 2 and "' ' at offset 3" in r.stderr and PLANT_ID_PATTERN in r.stderr, (
        r.stderr
    )
    assert "Traceback" not in r.stderr and not list(tmp_path.iterdir())


def test_schedule_refuses_a_bad_plant_id(tmp_path):
    from plantfuse_station.operation.scheduler import load_schedule

    p = tmp_path / "s.yaml"
    p.write_text(
        yaml.safe_dump(
            {"entries": [{"name": "night", "every": "1h", "plants": ["A-01", "../../etc"]}]}
        )
    )
    with pytest.raises(ConfigError) as e:
        load_schedule(p)
    assert "entries.0.plants" in str(e.value) and "starts with '.'" in str(e.value)


def test_daemon_refuses_a_bad_plant_id_on_the_socket(tmp_path):
    import asyncio

    from plantfuse_station.operation.daemon import Daemon

    d = Daemon(load_station(CONFIGS / "daemon_pushbroom.yaml"), out_dir=tmp_path)
    with pytest.raises(ValueError, match="offset 3"):
        asyncio.run(d._dispatch({"cmd": "capture", "plant_id": "bad plant/01"}))
    assert d.stats.captures == 0


def test_no_process_reserves_only_the_acquisition(tmp_path, monkeypatch):
    cfg = _with_stages(["fusion"])
    capture = estimate_capture_bytes(cfg)
    products, scratch = estimate_processing_bytes(cfg)
    reserve = int(cfg.storage.min_free_mb * 1e6) + reserve_bytes()
    assert products + scratch > 0
    monkeypatch.setattr(shutil, "disk_usage", lambda p: Usage(0, 0, capture + reserve + 1))
    assert check_disk(cfg, tmp_path, process=False) == ""
    refusal = check_disk(cfg, tmp_path)
    assert "not enough free disk" in refusal and "its processing" in refusal


def test_the_daemon_writes_every_capture_into_its_own_root(tmp_path):
    import asyncio

    from monitor_helpers import DaemonThread

    cfg = _with_stages([])
    root = tmp_path / "night"
    with DaemonThread(cfg, root, []) as dt:
        assert dt.loop is not None
        reply = asyncio.run_coroutine_threadsafe(
            dt.daemon._dispatch(
                {
                    "cmd": "capture",
                    "plant_id": "D-01",
                    "process": False,
                    "out_dir": str(tmp_path / "elsewhere"),
                }
            ),
            dt.loop,
        ).result(60)
        assert (
            reply["ok"] is False and reply["code"] == "out_mismatch" and str(root) in reply["error"]
        )
        reply = asyncio.run_coroutine_threadsafe(
            dt.daemon._dispatch(
                {"cmd": "capture", "plant_id": "D-01", "process": False, "out_dir": None}
            ),
            dt.loop,
        ).result(120)
    assert reply["ok"], reply
    assert Path(reply["result"]["mcap_path"]).parent == root
    assert not (tmp_path / "elsewhere").exists()
