"""The products MCAP carries the final point clouds as foxglove.PointCloud messages."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from mcap.reader import make_reader

from plantfuse_station.recordings.processing_queue import product_clouds, write_products_mcap
from plantfuse_station.stages.pipeline import StageData
from processing.cloud import SpectralCloud
from processing.multiview import MultiviewResult


def _cloud(n: int, view_id: int, frame: str = "station") -> SpectralCloud:
    rng = np.random.default_rng(view_id)
    return SpectralCloud(
        rng.uniform(-100, 100, (n, 3)),
        rng.uniform(0, 1, (n, 5)).astype(np.float32),
        np.linspace(650, 950, 5),
        quantity="reflectance",
        view_id=view_id,
        frame=frame,
    )


def test_clouds_are_written_as_foxglove_pointclouds(tmp_path: Path):
    clouds = [_cloud(300, 0), _cloud(200, 1)]

    merged = MultiviewResult(_cloud(150, 0, frame="holder"), [], [], [])
    found = product_clouds(StageData(clouds=clouds, multiview=merged))
    assert sorted(found) == ["multiview", "view00", "view01"]
    png = tmp_path / "q.png"
    png.write_bytes(b"\x89PNG fake")
    summary = {
        "stages_run": ["fusion"],
        "errors": {},
        "metrics": {"a": 1},
        "files": {"quicklook": str(png)},
    }
    path = write_products_mcap(tmp_path / "products.mcap", "cap-1", summary, found)
    msgs = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            msgs[channel.topic] = (schema.name, message.data)
    assert {
        "/products/cloud/view00",
        "/products/cloud/view01",
        "/products/cloud/multiview",
        "/products/quicklook",
    } <= set(msgs)
    name, data = msgs["/products/cloud/view01"]
    assert name == "foxglove.PointCloud"
    pc = PointCloud()
    pc.ParseFromString(data)
    assert pc.frame_id == "station" and len(pc.data) == 200 * pc.point_stride
    off = {f.name: f.offset for f in pc.fields}
    xyz = np.frombuffer(pc.data, np.uint8).reshape(200, pc.point_stride)
    x = xyz[:, off["x"] : off["x"] + 4].copy().view("<f4").ravel()
    np.testing.assert_allclose(x, clouds[1].points_mm[:, 0] / 1000.0, rtol=1e-6)
    holder = PointCloud()
    holder.ParseFromString(msgs["/products/cloud/multiview"][1])
    assert holder.frame_id == "holder"


def test_stamps_are_the_given_capture_time(tmp_path: Path):
    summary = {"stages_run": [], "errors": {}, "metrics": {}, "files": {}}
    path = write_products_mcap(
        tmp_path / "products.mcap",
        "cap-3",
        summary,
        {"view00": _cloud(10, 0)},
        stamp_ns=1_700_000_000_123_456_789,
    )
    with open(path, "rb") as f:
        assert {m.log_time for _, _, m in make_reader(f).iter_messages()} == {
            1_700_000_000_123_456_789
        }


def test_no_clouds_no_cloud_channels(tmp_path: Path):
    summary = {"stages_run": [], "errors": {}, "metrics": {}, "files": {}}
    path = write_products_mcap(
        tmp_path / "products.mcap", "cap-2", summary, product_clouds(StageData())
    )
    with open(path, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert not any(t.startswith("/products/cloud") for t in topics)
