"""Capture files as Foxglove reads them: opened with python-mcap and the protobuf decoder built from
the file's own schemas (not our reader), every JSON message validated by jsonschema against the
schema its channel carries, every image/calibration frame traced to the root of the frame tree,
and the events also on a foxglove.Log channel."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from drivers.sim.timeloop import run
from plantfuse_station.acquisition.capture import capture_async
from plantfuse_station.config import load_station
from plantfuse_station.recordings import frames, schemas

CONFIGS = Path(__file__).parent / "configs"
POSED = {
    "foxglove.RawImage",
    "foxglove.CameraCalibration",
    "foxglove.CompressedImage",
    "foxglove.PointCloud",
}


def _read(path: Path) -> dict:
    """Channels, schemas and decoded messages of a capture file, as a viewer sees them."""
    out: dict = {
        "json": defaultdict(list),
        "schemas": {},
        "frame_ids": defaultdict(set),
        "edges": {},
        "logs": [],
        "encodings": {},
    }
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        for ch in summary.channels.values():
            sch = summary.schemas[ch.schema_id]
            out["encodings"][ch.topic] = (ch.message_encoding, sch.encoding, sch.name)
            if ch.message_encoding == "json":
                out["schemas"][ch.topic] = json.loads(sch.data)
        factory, decoders = DecoderFactory(), {}
        for sch, ch, msg in reader.iter_messages():
            if ch.message_encoding == "json":
                out["json"][ch.topic].append(json.loads(msg.data))
                continue
            if ch.id not in decoders:
                decoders[ch.id] = factory.decoder_for(ch.message_encoding, sch)
            decoded = decoders[ch.id](msg.data)
            if sch.name in POSED:
                out["frame_ids"][decoded.frame_id].add(ch.topic)
            elif sch.name == "foxglove.FrameTransform":
                out["edges"][decoded.child_frame_id] = decoded.parent_frame_id
            elif sch.name == "foxglove.FrameTransforms":
                for tf in decoded.transforms:
                    out["edges"][tf.child_frame_id] = tf.parent_frame_id
            elif sch.name == "foxglove.Log":
                out["logs"].append(decoded)
    return out


def _capture(config: str, tmp: Path) -> Path:
    cfg = load_station(CONFIGS / config)
    res = run(capture_async(cfg, "viewer-1", tmp, process=False))
    assert res.outcome.outcome == "completed", res.outcome.reason
    return res.mcap_path


@pytest.fixture(scope="module", params=["daemon_pushbroom.yaml", "daemon_snapshot.yaml"])
def recorded(request, tmp_path_factory) -> tuple[str, dict]:
    path = _capture(request.param, tmp_path_factory.mktemp("viewers"))
    return request.param, _read(path)


def test_every_json_channel_carries_a_real_schema_that_validates_its_messages(recorded) -> None:
    config, got = recorded
    expected = {
        schemas.TOPIC_EVENTS,
        schemas.TOPIC_LIGHTS,
        schemas.TOPIC_LINE_META if "pushbroom" in config else schemas.TOPIC_SNAPSHOT_META,
    }
    assert expected <= set(got["schemas"])
    for topic, schema in got["schemas"].items():
        jsonschema.Draft202012Validator.check_schema(schema)
        assert schema.get("properties") and schema.get("required"), (
            f"{topic}: schema names no field"
        )
        validator = jsonschema.Draft202012Validator(schema)
        assert got["json"][topic], f"{topic}: no message"
        for i, message in enumerate(got["json"][topic]):
            errors = [e.message for e in validator.iter_errors(message)]
            assert not errors, f"{topic} message {i}: {errors}"
    assert got["encodings"][schemas.TOPIC_EVENTS][1:] == ("jsonschema", "plantfuse.CaptureEvent")


def test_a_message_that_breaks_its_model_fails_its_schema(recorded) -> None:
    """The schemas are strict where the data is (so the test above can fail)."""
    _, got = recorded
    lamps = jsonschema.Draft202012Validator(got["schemas"][schemas.TOPIC_LIGHTS])
    assert not lamps.is_valid({"name": "lamp", "on": "yes"})
    assert not lamps.is_valid({"name": "lamp", "on": True, "colour": "red"})
    events = jsonschema.Draft202012Validator(got["schemas"][schemas.TOPIC_EVENTS])
    assert not events.is_valid({"event": "started"})  # no time
    assert events.is_valid({"event": "outcome", "time_ns": 1, "outcome": "failed", "reason": "x"})
    assert not events.is_valid({"event": "outcome", "time_ns": 1, "lines": 3})  # not its field
    assert not events.is_valid({"event": "no such event", "time_ns": 1})


def test_every_frame_used_by_an_image_reaches_the_station_root(recorded) -> None:
    config, got = recorded
    used = set(got["frame_ids"])
    assert {"depth", "line_camera" if "pushbroom" in config else "snapshot_camera"} <= used
    edges = got["edges"]
    for frame in used | set(edges):
        seen, f = [], frame
        while f != frames.ROOT_FRAME:
            assert f in edges, (
                f"frame {frame!r} (used on {sorted(got['frame_ids'].get(frame, ()))}) stops at "
                f"{f!r}, which has no parent; tree {edges}"
            )
            assert f not in seen, f"frame cycle {seen}"
            seen.append(f)
            f = edges[f]
    cfg = load_station(CONFIGS / config)
    assert {frames.lamp_frame(lamp.name) for lamp in cfg.devices.lights} <= set(edges)
    assert ("platform" if "pushbroom" in config else "holder") in edges


def test_events_are_also_foxglove_log_lines(recorded) -> None:
    _, got = recorded
    events = got["json"][schemas.TOPIC_EVENTS]
    logs = got["logs"]
    assert len(logs) == len(events)
    assert [lg.message.split(":")[0] for lg in logs] == [e["event"] for e in events]
    outcome = logs[-1]
    assert (
        outcome.message.startswith("outcome: outcome=completed") and outcome.level == outcome.INFO
    )
    assert outcome.name.startswith("capture ")


def test_the_log_level_follows_what_happened() -> None:
    from foxglove_schemas_protobuf.Log_pb2 import Log

    assert (
        schemas.event_log({"event": "outcome", "outcome": "failed", "reason": "x"}, 1, "c").level
        == Log.ERROR
    )
    assert (
        schemas.event_log({"event": "outcome", "outcome": "partial"}, 1, "c").level == Log.WARNING
    )
    assert (
        schemas.event_log({"event": "safe_state", "problems": ["x"]}, 1, "c").level == Log.WARNING
    )
    assert (
        schemas.event_log({"event": "lights_on", "warmup_s": 2.0}, 1, "c").message
        == "lights_on: warmup_s=2"
    )


def test_each_event_s_fields_are_the_event_model_s_fields() -> None:
    """The per-event table and the model's optional fields are the same set (a field no event
    carries, or an event field the model does not describe, is a drift)."""
    from plantfuse_station.recordings.messages import EVENT_FIELDS, CaptureEvent

    used = {f for fields in EVENT_FIELDS.values() for f in fields}
    assert used == set(CaptureEvent.model_fields) - {"event", "time_ns"}
    with pytest.raises(ValueError, match="event 'done' carries no lines"):
        CaptureEvent.model_validate({"event": "done", "time_ns": 1, "lines": 3})
