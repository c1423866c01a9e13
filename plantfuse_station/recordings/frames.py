"""The station's fixed frame tree, as one ``foxglove.FrameTransforms`` message.

Foxglove's 3-D panel places an image, a camera calibration or a point cloud by its ``frame_id``;
a frame it cannot trace back to a root floats unattached. A capture file therefore records, once
at its start, where every sensor and lamp is in the station frame (docs/conventions.md):

- ``line_camera``, ``depth``, ``snapshot_camera``: the camera frame (OpenCV axes: x right, y down,
  z forward) at the mounting the station file states (``devices.<camera>.pose``, the nominal,
  tape-measured pose an operator knows; ``drivers.geometry.Pose`` maps camera -> station), so
  the transform's translation is the optical centre and its rotation the camera axes;
- ``lamp/<name>``: each lamp's filament position, unrotated.

The moving frames (``platform`` on ``/stage/pose``, ``holder`` on ``/holder/pose``) hang from the
same root. Translations in metres, as Foxglove expects.
"""

from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from scipy.spatial.transform import Rotation

from drivers.geometry import Pose
from plantfuse_station.config import StationConfig
from plantfuse_station.recordings.schemas import stamp

ROOT_FRAME = "station"


def lamp_frame(name: str) -> str:
    """The frame id of a lamp."""
    return f"lamp/{name}"


def _transform(child: str, pose: Pose, timestamp_ns: int) -> FrameTransform:
    ft = FrameTransform(
        timestamp=stamp(timestamp_ns), parent_frame_id=ROOT_FRAME, child_frame_id=child
    )
    ft.translation.x, ft.translation.y, ft.translation.z = (
        np.asarray(pose.translation, float) / 1000.0
    ).tolist()
    x, y, z, w = Rotation.from_matrix(pose.rotation).as_quat().tolist()
    ft.rotation.x, ft.rotation.y, ft.rotation.z, ft.rotation.w = x, y, z, w
    return ft


def station_frames(cfg: StationConfig) -> dict[str, Pose]:
    """Every fixed sensor and lamp frame of a station, by frame id, as its pose in the station frame."""
    d = cfg.devices
    frames: dict[str, Pose] = {"depth": d.depth.pose.to_pose()}
    if d.line_camera is not None:
        frames["line_camera"] = d.line_camera.pose.to_pose()
    if d.snapshot_camera is not None:
        frames["snapshot_camera"] = d.snapshot_camera.pose.to_pose()
    for light in d.lights:
        frames[lamp_frame(light.name)] = Pose(np.eye(3), np.asarray(light.position_mm, float))
    return frames


def station_frame_transforms(cfg: StationConfig, timestamp_ns: int) -> FrameTransforms:
    """The fixed frame tree of a station as one message (see the module docstring)."""
    return FrameTransforms(
        transforms=[
            _transform(child, pose, timestamp_ns) for child, pose in station_frames(cfg).items()
        ]
    )
