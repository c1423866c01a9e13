"""Station files with several pushbroom heads: valid forms, the one-head form as one head, and
each mistake named by its field."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

from plantfuse_station.config import ConfigError, load_station, parse_station

ROOT = Path(__file__).resolve().parents[1]
TWO = ROOT / "configs" / "pushbroom-two-heads.sim.yaml"


def two() -> dict:
    return yaml.safe_load(TWO.read_text())


def problems(data: dict) -> list[tuple[str, str, object]]:
    with pytest.raises(ConfigError) as exc:
        parse_station(data, "test.yaml")
    return exc.value.problems


def test_two_head_file_has_both_heads_primary_first() -> None:
    cfg = load_station(TWO)
    assert cfg.head_names() == ["top", "side"]
    top, side = cfg.devices.head_list()
    # the primary head is what one-head code reads as line_camera / depth
    assert cfg.devices.line_camera == top.line_camera
    assert cfg.devices.depth == top.depth
    assert side.line_camera.pose.rotation_deg[1] == 45.0
    assert cfg.devices.multi_head


def test_one_head_file_is_one_head_named_top() -> None:
    cfg = load_station(ROOT / "configs" / "pushbroom.sim.yaml")
    assert cfg.devices.heads is None
    (head,) = cfg.devices.head_list()
    assert head.name == "top"
    assert head.line_camera == cfg.devices.line_camera and head.depth == cfg.devices.depth
    assert cfg.for_head("top") is cfg
    assert not cfg.devices.multi_head


def test_for_head_puts_that_head_first() -> None:
    cfg = load_station(TWO)
    side = cfg.for_head("side")
    assert side.devices.line_camera == cfg.devices.head_list()[1].line_camera
    assert side.devices.depth == cfg.devices.head_list()[1].depth
    assert side.head_names() == ["side", "top"]
    with pytest.raises(ValueError, match="unknown head 'front'"):
        cfg.for_head("front")


def test_dumped_two_head_config_reads_back() -> None:
    """The recording's header holds the config as JSON; replay reads it back."""
    import json

    cfg = load_station(TWO)
    again = parse_station(json.loads(cfg.model_dump_json()), "again.yaml")
    assert again.devices == cfg.devices


def test_duplicate_head_names() -> None:
    d = two()
    d["devices"]["heads"][1]["name"] = "top"
    ((loc, msg, _),) = problems(d)
    assert loc == "devices"
    assert "head names must be unique; repeated: ['top']" in msg


def test_head_without_depth_sensor() -> None:
    d = two()
    del d["devices"]["heads"][1]["depth"]
    ((loc, msg, _),) = problems(d)
    assert loc == "devices.heads.1"
    assert "head 'side' has no depth sensor" in msg


def test_head_name_must_be_a_plain_word() -> None:
    d = two()
    d["devices"]["heads"][1]["name"] = "Side View"
    ((loc, _, value),) = problems(d)
    assert loc == "devices.heads.1.name"
    assert value == "Side View"


def test_top_level_camera_beside_heads_must_be_the_first_head() -> None:
    d = two()
    other = copy.deepcopy(d["devices"]["heads"][1]["line_camera"])
    d["devices"]["line_camera"] = other
    ((loc, msg, _),) = problems(d)
    assert loc == "devices"
    assert "must be the first head's ('top')" in msg


def test_heads_share_one_frame_rate() -> None:
    d = two()
    d["devices"]["heads"][1]["line_camera"]["frame_rate_hz"] = 50.0
    ((loc, msg, _),) = problems(d)
    assert "one frame rate" in msg and "[50.0, 60.0]" in msg


def test_empty_heads_list() -> None:
    d = two()
    d["devices"]["heads"] = []
    d["devices"]["line_camera"] = two()["devices"]["heads"][0]["line_camera"]
    d["devices"]["depth"] = two()["devices"]["heads"][0]["depth"]
    ((loc, msg, _),) = problems(d)
    assert "at least one head" in msg


def test_heads_on_a_snapshot_station() -> None:
    d = yaml.safe_load((ROOT / "configs" / "snapshot.sim.yaml").read_text())
    d["devices"]["heads"] = two()["devices"]["heads"]
    msgs = [m for _, m, _ in problems(d)]
    assert any("pushbroom heads" in m for m in msgs)
