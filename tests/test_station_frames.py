"""The frame tree a capture file records (recordings/frames.py) and the JSON Schemas of its JSON
channels (recordings/messages.py), without a capture (the capture files themselves:
tests/test_mcap_viewers.py)."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from plantfuse_station.config import load_station
from plantfuse_station.recordings import frames, messages, schemas

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", ["pushbroom.sim.yaml", "snapshot.sim.yaml"])
def test_every_sensor_and_lamp_hangs_from_the_station_at_its_mounting(name) -> None:
    cfg = load_station(ROOT / "configs" / name)
    msg = frames.station_frame_transforms(cfg, 1_700_000_000_000_000_123)
    by = {tf.child_frame_id: tf for tf in msg.transforms}
    cams = {"depth": cfg.devices.depth}
    cams.update(
        {
            k: getattr(cfg.devices, k)
            for k in ("line_camera", "snapshot_camera")
            if getattr(cfg.devices, k)
        }
    )
    assert set(by) == set(cams) | {frames.lamp_frame(lamp.name) for lamp in cfg.devices.lights}
    for tf in msg.transforms:
        assert tf.parent_frame_id == frames.ROOT_FRAME
        assert schemas.stamp_ns(tf.timestamp) == 1_700_000_000_000_000_123
    for child, dev in cams.items():
        pose = dev.pose.to_pose()
        tf = by[child]
        t_mm = np.array([tf.translation.x, tf.translation.y, tf.translation.z]) * 1000.0
        np.testing.assert_allclose(
            t_mm, pose.translation, atol=1e-9
        )  # the optical centre, in metres
        q = [tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w]
        np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), pose.rotation, atol=1e-12)
        # camera -> station: the optical axis (camera +z) looks down at the plant, or across for the snapshot rig
        assert pose.rotation[2, 2] < -0.5, (child, pose.rotation[:, 2])
    for lamp in cfg.devices.lights:
        tf = by[frames.lamp_frame(lamp.name)]
        np.testing.assert_allclose(
            np.array([tf.translation.x, tf.translation.y, tf.translation.z]) * 1000,
            lamp.position_mm,
        )
        assert tf.rotation.w == 1.0


EXAMPLES = {
    schemas.TOPIC_LINE_META: {
        "index": 3,
        "timestamp_ns": 10,
        "mid_exposure_ns": 16,
        "stage_position_mm": 100.25,
        "exposure_ms": 12.0,
        "saturated_fraction": 0.0,
    },
    schemas.TOPIC_SNAPSHOT_META: {
        "view": 0,
        "angle_deg": 0.01,
        "commanded_deg": 0.0,
        "bands": 2,
        "rows": 4,
        "cols": 5,
        "wavelengths_nm": [650.0, 662.5],
        "exposure_ms": 25.0,
        "timestamp_ns": 1,
        "sequence": 0,
    },
    schemas.TOPIC_LIGHTS: {"name": "halogen", "on": False, "safe": True},
    schemas.TOPIC_EVENTS: {
        "event": "scan_done",
        "time_ns": 5,
        "lines_recorded": 130,
        "lines_lost": 0,
    },
}


@pytest.mark.parametrize("topic", sorted(EXAMPLES))
def test_the_schema_of_each_json_channel_is_its_model(topic) -> None:
    name, raw = schemas.json_schema_for(topic)
    schema = json.loads(raw)
    jsonschema.Draft202012Validator.check_schema(schema)
    assert name.startswith("plantfuse.") and schema["title"] == name
    model = schemas.JSON_MODELS[topic]
    assert set(schema["required"]) == {n for n, f in model.model_fields.items() if f.is_required()}
    jsonschema.validate(EXAMPLES[topic], schema)
    model.model_validate(EXAMPLES[topic])  # the same message passes the pydantic model
    wrong = dict(EXAMPLES[topic])
    wrong[sorted(schema["required"])[0]] = {"not": "this"}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(wrong, schema)


def test_a_topic_without_a_model_keeps_the_generic_schema() -> None:
    assert schemas.json_schema_for("/somewhere/else") == ("somewhere.else", schemas.JSON_SCHEMA)
    assert (
        messages.json_schema_bytes(messages.LampState)
        == schemas.json_schema_for(schemas.TOPIC_LIGHTS)[1]
    )
