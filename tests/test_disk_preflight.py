"""The disk preflight counts the processing a capture will need, not only the capture."""

from __future__ import annotations

import shutil
from collections import namedtuple
from pathlib import Path

import pytest

from plantfuse_station.acquisition import preflight
from plantfuse_station.config import load_station
from plantfuse_station.acquisition.disk_reserve import reserve_bytes
from plantfuse_station.acquisition.sequence import (
    check_disk,
    estimate_capture_bytes,
    estimate_processing_bytes,
)

CONFIGS = Path(__file__).parent / "configs"
Usage = namedtuple("Usage", "total used free")


def _cfg(stages: list[str]):
    cfg = load_station(CONFIGS / "daemon_pushbroom.yaml")
    return cfg.model_copy(
        update={"processing": cfg.processing.model_copy(update={"stages": stages})}
    )


def _free(monkeypatch, free: int) -> None:
    monkeypatch.setattr(shutil, "disk_usage", lambda p: Usage(free * 2, free, free))


def test_processing_scratch_and_envi_export_are_counted(monkeypatch, tmp_path):
    monkeypatch.delenv("PLANTFUSE_CACHE_DIR", raising=False)
    cfg = _cfg(["fusion", "traits"])
    capture = estimate_capture_bytes(cfg)
    products, scratch = estimate_processing_bytes(cfg)
    lc = cfg.devices.line_camera
    cube = int(cfg.expected_lines() * 1.15) * lc.pixels * lc.bands.count * 2
    assert (
        scratch == cube and products == cube + cube // 20
    )  # cube scratch; ENVI export + small products
    reserve = (
        int(cfg.storage.min_free_mb * 1e6) + reserve_bytes()
    )  # min_free_mb + the recording's reserve
    _free(monkeypatch, capture + reserve + 1)  # room for the capture alone
    msg = check_disk(cfg, tmp_path / "captures")
    assert "its processing" in msg and "fusion" in msg
    _free(monkeypatch, capture + products + scratch + reserve + 1)
    assert check_disk(cfg, tmp_path / "captures") == ""
    # no fusion stage: no ENVI export; no stages at all: nothing but the capture
    assert estimate_processing_bytes(_cfg(["preview"]))[0] < products / 10
    assert estimate_processing_bytes(_cfg([])) == (0, 0)
    _free(monkeypatch, capture + reserve + 1)
    assert check_disk(_cfg([]), tmp_path) == ""


def test_scratch_on_another_disk_is_checked_there(monkeypatch, tmp_path):
    cfg = _cfg(["fusion"])
    capture = estimate_capture_bytes(cfg)
    products, scratch = estimate_processing_bytes(cfg)
    reserve = (
        int(cfg.storage.min_free_mb * 1e6) + reserve_bytes()
    )  # min_free_mb + the recording's reserve
    cache = tmp_path / "cache"
    cache.mkdir()
    monkeypatch.setenv("PLANTFUSE_CACHE_DIR", str(cache))
    monkeypatch.setattr(preflight, "_same_disk", lambda a, b: False)
    free = {"cache": scratch - 1, "out": capture + products + reserve + 1}
    monkeypatch.setattr(
        shutil,
        "disk_usage",
        lambda p: Usage(0, 0, free["cache"] if Path(p) == cache else free["out"]),
    )
    assert "PLANTFUSE_CACHE_DIR" in check_disk(cfg, tmp_path)
    free["cache"] = scratch + 1
    assert check_disk(cfg, tmp_path) == ""  # the scratch is not counted twice on the capture disk


@pytest.mark.parametrize("stages", [["fusion"], []])
def test_refusal_keeps_naming_min_free_mb(monkeypatch, tmp_path, stages):
    monkeypatch.delenv("PLANTFUSE_CACHE_DIR", raising=False)
    _free(monkeypatch, 1000)
    assert "min_free_mb" in check_disk(_cfg(stages), tmp_path)
