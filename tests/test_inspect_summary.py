"""``plantfuse inspect``: lamp states and the safe state, the outcome of partial and damaged files in
words (no ``None``), and a products file recognised as such."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.reader import make_reader

from drivers.sim.timeloop import run
from plantfuse_station.acquisition.capture import capture_async
from plantfuse_station.acquisition.recorder import Recorder
from plantfuse_station.cli import main
from plantfuse_station.config import load_station
from plantfuse_station.recordings import schemas
from plantfuse_station.recordings.inspect import format_inspection, inspect_capture
from tests.fakes.mcap_damage import chunk_layout

CONFIGS = Path(__file__).parent / "configs"


@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    cfg = load_station(CONFIGS / "daemon_pushbroom.yaml")  # stages: [preview]
    res = run(capture_async(cfg, "inspect-1", tmp_path_factory.mktemp("insp"), process=True))
    assert res.outcome.outcome == "completed", res.outcome.reason
    return cfg, res


def test_a_completed_capture_shows_its_lamps_and_that_it_was_left_safe(processed) -> None:
    cfg, res = processed
    d = inspect_capture(res.mcap_path)
    assert d["kind"] == "capture" and d["outcome"] == "completed" and d["outcome_recorded"] == "yes"
    names = [lamp.name for lamp in cfg.devices.lights]
    assert sorted(d["lamps"]) == sorted(names)
    for name in names:
        assert d["lamps"][name]["last"] == "off" and d["lamps"][name]["off_when_made_safe"]
        assert d["lamps"][name]["switched"] >= 2  # on for the scan, off for the dark lines
    assert d["safe"]["left_safe"] == "yes"
    text = format_inspection(d)
    assert "  safe      yes: axes stopped, lamps off (confirmed: " in text
    assert f"{names[0]} off (switched " in text and "None" not in text
    assert "lost 0, late 0" in text


def test_a_truncated_capture_says_partial_in_words(processed, tmp_path) -> None:
    _, res = processed
    data = res.mcap_path.read_bytes()
    with open(res.mcap_path, "rb") as f:
        summary = make_reader(f).get_summary()
    line_channels = {c.id for c in summary.channels.values() if c.topic == schemas.TOPIC_LINE}
    outcome_at = min(m.offset for m in summary.metadata_indexes if m.name == "outcome")
    # a chunk in the middle of the scan's lines, written before the outcome record (the chunk in
    # progress at the end is written after it): the scan's end event comes after the last line,
    # so it is in that chunk or a later one and is cut away with the outcome, however chunks fell
    spans = [
        s
        for s in chunk_layout(data)
        if any(ch in line_channels for ch, _ in s.messages) and s.end <= outcome_at
    ]
    assert spans, "no chunk of lines before the outcome record: nothing to cut"
    cut = spans[len(spans) // 2]
    p = tmp_path / "cut.mcap"
    p.write_bytes(data[: (cut.offset + cut.end) // 2])
    d = inspect_capture(p)
    assert d["outcome"] == "partial" and d["outcome_recorded"] == "no"
    assert "cut short before its outcome" in d["reason"] and "truncated at byte" in d["reason"]
    assert d["safe"]["left_safe"] == "unknown"
    text = format_inspection(d)
    assert "None" not in text and "null" not in json.dumps(d["lines"])
    assert "lost and late not recorded (the file ends before the scan finished)" in text
    assert "outcome   partial: the recording was cut short" in text


def test_a_capture_left_unsafe_says_so(tmp_path) -> None:
    """A file whose outcome lists safe-state problems and whose lamp was last recorded on."""
    p = tmp_path / "unsafe.mcap"
    rec = Recorder(p, flush_interval_s=0.1).open()
    rec.metadata(
        "capture",
        {
            "capture_id": "x",
            "station_id": "s",
            "plant_id": "p",
            "family": "snapshot",
            "views_expected": 2,
        },
    )
    rec.json(schemas.TOPIC_LIGHTS, {"name": "halogen", "on": True}, 10)
    rec.json(
        schemas.TOPIC_EVENTS,
        {"event": "outcome", "time_ns": 20, "outcome": "failed", "reason": "relay"},
        20,
    )
    outcome = {
        "outcome": "failed",
        "reason": "relay",
        "safe_errors": ["halogen: relay did not open"],
    }
    rec.metadata("outcome", {"json": json.dumps(outcome), "outcome": "failed", "reason": "relay"})
    rec.close()
    d = inspect_capture(p)
    assert d["safe"] == {
        "left_safe": "no",
        "detail": "halogen: relay did not open; lamp halogen last recorded on",
    }
    text = format_inspection(d)
    assert (
        "lamps     halogen on (switched 1x)" in text
        and "safe      no: halogen: relay did not open" in text
    )
    assert "views     expected 2, recorded 0" in text


def test_a_products_file_is_recognised_as_such(processed, capsys) -> None:
    _, res = processed
    products = res.mcap_path.with_suffix("") / "products.mcap"
    assert products.exists()
    d = inspect_capture(products)
    assert d["kind"] == "products" and d["capture_id"] == res.mcap_path.stem
    assert "preview" in d["stages_run"] and d["errors"] == {}
    assert d["images"] and all(t.startswith("/products/") for t in d["images"])
    assert main(["inspect", str(products)]) == 0
    out = capsys.readouterr().out
    assert (
        f"products  of capture {res.mcap_path.stem}" in out
        and "stages    " in out
        and "preview" in out
    )
    assert "no outcome" not in out and "incomplete" not in out and "None" not in out
