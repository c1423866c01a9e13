"""Message layouts of a capture MCAP: foxglove protobuf schemas for arrays, JSON for events.

Topics (one channel each; ``log_time`` = host receive time, the message ``timestamp`` = device
time, both UTC ns):

=============================  =========================  ============================================
topic                          schema                     content
=============================  =========================  ============================================
``/depth/image``               foxglove.RawImage 32FC1    one raw depth frame, z in mm, NaN invalid
``/depth/amplitude``           foxglove.RawImage 32FC1    ToF IR amplitude of the same frame
``/depth/color``               foxglove.RawImage rgb8     RGB-D colour (depth registered to it)
``/depth/calibration``         foxglove.CameraCalibration depth intrinsics (K, P) and lens distortion D (plumb_bob)
``/line_camera/line``          foxglove.RawImage mono16   one pushbroom line: ``height`` = pixels,
                                                          ``width`` = bands (the (pixels, bands)
                                                          array as delivered, row-major, LE)
``/line_camera/line_meta``     JSON                       index, device stamp, measured stage
                                                          position at mid-exposure, exposure
``/line_camera/dark``          foxglove.RawImage mono16   a line with no light on the sensor (lamps
                                                          off or shutter closed): the capture's dark
``/stage/pose``                foxglove.FrameTransform    measured stage position (platform frame
                                                          in station frame: translation -p Y)
``/holder/pose``               foxglove.FrameTransform    holder angle (rotation about Z)
``/snapshot/cube``             foxglove.RawImage mono16   a (rows, cols, bands) snapshot cube stored
                                                          band-sequential: ``height`` = bands*rows,
                                                          band b in rows [b*rows, (b+1)*rows)
``/snapshot/dark``             foxglove.RawImage mono16   a snapshot frame with the lamps off, before
                                                          the views (the capture's dark), laid out as
                                                          ``/snapshot/cube``; ``sequence`` = frame
``/snapshot/calibration``      foxglove.CameraCalibration snapshot intrinsics
``/snapshot/meta``             JSON                       view, angle, wavelengths, exposure, bands
``/lights``                    JSON                       lamp name, on/off
``/capture/events``            JSON                       capture sequence events (phase, outcome)
``/capture/log``               foxglove.Log               the same events as log lines (Foxglove's
                                                          Log panel), level by what happened
``/station/frames``            foxglove.FrameTransforms   the fixed frame tree, once at the start:
                                                          every sensor and lamp in the station frame
=============================  =========================  ============================================

Every JSON channel carries the JSON Schema of its pydantic model (``recordings/messages.py``).
Frames: ``station`` is the root; ``platform`` (stage) and ``holder`` (rotation) move with their
pose topics; ``line_camera``, ``depth``, ``snapshot_camera`` (the ``frame_id`` of their images and
calibrations) and ``lamp/<name>`` hang from ``station`` at the mounting the station file states
(``recordings/frames.py``).

Every RawImage is lossless: the decoders below give back the exact arrays.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.timestamp_pb2 import Timestamp
from pydantic import BaseModel

from drivers.geometry import PinholeIntrinsics
from plantfuse_station.recordings import messages

TOPIC_DEPTH = "/depth/image"
TOPIC_AMPLITUDE = "/depth/amplitude"
TOPIC_COLOR = "/depth/color"
TOPIC_DEPTH_CAL = "/depth/calibration"
TOPIC_LINE = "/line_camera/line"
TOPIC_LINE_META = "/line_camera/line_meta"
TOPIC_DARK_LINE = (
    "/line_camera/dark"  # lines with the lamps off (or the shutter closed): the capture's dark
)
TOPIC_STAGE = "/stage/pose"
TOPIC_HOLDER = "/holder/pose"
TOPIC_SNAPSHOT = "/snapshot/cube"
TOPIC_SNAPSHOT_DARK = (
    "/snapshot/dark"  # frames with the lamps off before the views: the capture's dark
)
TOPIC_SNAPSHOT_CAL = "/snapshot/calibration"
TOPIC_SNAPSHOT_META = "/snapshot/meta"
TOPIC_LIGHTS = "/lights"
TOPIC_EVENTS = "/capture/events"
TOPIC_LOG = "/capture/log"
TOPIC_FRAMES = "/station/frames"

HEADS_PREFIX = "/heads/"  # the topics of a several-head station's other heads: /heads/<name>/...


def head_topic(topic: str, head: str | None) -> str:
    """The topic ``topic`` of pushbroom head ``head``: the primary head (None) keeps the one-head
    topics (``/line_camera/line``), another head has its own (``/heads/side/line_camera/line``)."""
    return topic if head is None else f"{HEADS_PREFIX}{head}{topic}"


def head_frame_id(frame_id: str, head: str | None) -> str:
    """The frame id ``frame_id`` (``line_camera``, ``depth``) of pushbroom head ``head``: the
    primary head (None) keeps the one-head name, another head's is prefixed (``side_depth``), as
    its devices are named."""
    return frame_id if head is None else f"{head}_{frame_id}"


def split_head_topic(topic: str) -> tuple[str | None, str]:
    """(head, one-head topic) of a recorded topic; head None for the primary head's topics."""
    if not topic.startswith(HEADS_PREFIX):
        return None, topic
    rest = topic[len(HEADS_PREFIX) :]
    head, sep, tail = rest.partition("/")
    if not head or not sep:
        return None, topic
    return head, "/" + tail


# the topics each pushbroom head records on its own (the others -- stage poses, lamps, events --
# the heads share)
HEAD_TOPICS = frozenset(
    {
        TOPIC_DEPTH,
        TOPIC_AMPLITUDE,
        TOPIC_COLOR,
        TOPIC_DEPTH_CAL,
        TOPIC_LINE,
        TOPIC_LINE_META,
        TOPIC_DARK_LINE,
    }
)

PROTO_TYPES = {
    "RawImage": RawImage,
    "CameraCalibration": CameraCalibration,
    "FrameTransform": FrameTransform,
    "CompressedImage": CompressedImage,
    "FrameTransforms": FrameTransforms,
    "Log": Log,
}

# the model of every JSON channel: its schema record is the model's JSON Schema
JSON_MODELS: dict[str, type[BaseModel]] = {
    TOPIC_LINE_META: messages.LineMeta,
    TOPIC_SNAPSHOT_META: messages.SnapshotMeta,
    TOPIC_LIGHTS: messages.LampState,
    TOPIC_EVENTS: messages.CaptureEvent,
}

# encodings: numpy dtype and channels of each RawImage encoding used here (little-endian)
_ENCODINGS: dict[str, tuple[str, int]] = {
    "mono16": ("<u2", 1),
    "32FC1": ("<f4", 1),
    "rgb8": ("u1", 3),
    "mono8": ("u1", 1),
}

JSON_SCHEMA = json.dumps(
    {"type": "object"}
).encode()  # a JSON topic with no model (none in a capture)


def json_schema_for(topic: str) -> tuple[str, bytes]:
    """Name and JSON Schema bytes of the schema record a JSON topic's channel refers to."""
    model = JSON_MODELS.get(split_head_topic(topic)[1])
    if model is None:
        return topic.strip("/").replace("/", "."), JSON_SCHEMA
    return str(model.model_config.get("title") or model.__name__), messages.json_schema_bytes(model)


class SchemaError(ValueError):
    """A message in a capture file does not have the layout this module writes."""


def stamp(ns: int) -> Timestamp:
    ts = Timestamp()
    ts.seconds, ts.nanos = divmod(int(ns), 1_000_000_000)
    return ts


def stamp_ns(ts: Timestamp) -> int:
    return int(ts.seconds) * 1_000_000_000 + int(ts.nanos)


# ------------------------------------------------------------------------------ RawImage
def _image_array(array: np.ndarray, encoding: str) -> tuple[np.ndarray, int]:
    """``array`` as the contiguous little-endian array of ``encoding``, and its channel count;
    :class:`SchemaError` for a shape the encoding does not take."""
    dtype, channels = _ENCODINGS[encoding]
    a = np.ascontiguousarray(array, dtype=np.dtype(dtype))
    if (channels == 1 and a.ndim != 2) or (
        channels > 1 and (a.ndim != 3 or a.shape[2] != channels)
    ):
        raise SchemaError(
            f"{encoding} image needs shape (H, W{', %d' % channels if channels > 1 else ''}), "
            f"got {a.shape}"
        )
    return a, channels


def raw_image(array: np.ndarray, encoding: str, timestamp_ns: int, frame_id: str) -> RawImage:
    """A RawImage of a 2-D (or H x W x 3 for rgb8) array, stored little-endian, row-major."""
    a, channels = _image_array(array, encoding)
    h, w = a.shape[:2]
    return RawImage(
        timestamp=stamp(timestamp_ns),
        frame_id=frame_id,
        width=w,
        height=h,
        encoding=encoding,
        step=w * channels * a.dtype.itemsize,
        data=a.tobytes(),
    )


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b, n = n & 0x7F, n >> 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


_RAW_IMAGE_DATA_TAG = bytes(
    [(RawImage.DESCRIPTOR.fields_by_name["data"].number << 3) | 2]
)  # length-delimited


def raw_image_parts(
    array: np.ndarray, encoding: str, timestamp_ns: int, frame_id: str
) -> tuple[bytes, memoryview]:
    """The serialised :func:`raw_image` message as two buffers, its head and the array's own
    bytes (no copy of a contiguous little-endian array): the head is the message without
    ``data``, then ``data``'s tag and length. Protobuf parsers read fields in any order, so
    ``head + bytes(view)`` parses to the same RawImage as ``raw_image(...)``."""
    a, channels = _image_array(array, encoding)
    h, w = a.shape[:2]
    head = RawImage(
        timestamp=stamp(timestamp_ns),
        frame_id=frame_id,
        width=w,
        height=h,
        encoding=encoding,
        step=w * channels * a.dtype.itemsize,
    ).SerializeToString()
    view = a.reshape(-1).view(np.uint8).data
    return head + _RAW_IMAGE_DATA_TAG + _varint(view.nbytes), view


def snapshot_image_parts(
    cube: np.ndarray, timestamp_ns: int, frame_id: str = "snapshot_camera"
) -> tuple[bytes, memoryview]:
    """:func:`snapshot_image` as :func:`raw_image_parts` gives it (the band-sequential copy is
    the only one)."""
    if cube.ndim != 3:
        raise SchemaError(f"snapshot cube must be (rows, cols, bands), got shape {cube.shape}")
    rows, cols, bands = cube.shape
    planar = np.ascontiguousarray(np.moveaxis(cube, 2, 0)).reshape(bands * rows, cols)
    return raw_image_parts(planar, "mono16", timestamp_ns, frame_id)


def decode_raw_image(msg: RawImage, where: str = "") -> np.ndarray:
    """The array a RawImage holds (a copy-free view of its bytes where possible)."""
    if msg.encoding not in _ENCODINGS:
        raise SchemaError(f"{where}: unsupported RawImage encoding {msg.encoding!r}")
    dtype, channels = _ENCODINGS[msg.encoding]
    item = np.dtype(dtype).itemsize
    row = msg.width * channels * item
    if msg.step < row or len(msg.data) != msg.step * msg.height:
        raise SchemaError(
            f"{where}: RawImage {msg.width}x{msg.height} {msg.encoding} with step {msg.step} "
            f"does not match its {len(msg.data)} data bytes"
        )
    buf = np.frombuffer(msg.data, dtype=np.uint8).reshape(msg.height, msg.step)[:, :row]
    a = np.ascontiguousarray(buf).view(np.dtype(dtype))
    shape = (msg.height, msg.width, channels) if channels > 1 else (msg.height, msg.width)
    return a.reshape(shape).astype(np.dtype(dtype).newbyteorder("="), copy=False)


def snapshot_image(
    cube: np.ndarray, timestamp_ns: int, frame_id: str = "snapshot_camera"
) -> RawImage:
    """(rows, cols, bands) cube -> mono16 RawImage of height bands*rows (band-sequential)."""
    if cube.ndim != 3:
        raise SchemaError(f"snapshot cube must be (rows, cols, bands), got shape {cube.shape}")
    rows, cols, bands = cube.shape
    planar = np.ascontiguousarray(np.moveaxis(cube, 2, 0)).reshape(bands * rows, cols)
    return raw_image(planar, "mono16", timestamp_ns, frame_id)


def decode_snapshot(msg: RawImage, bands: int, where: str = "") -> np.ndarray:
    a = decode_raw_image(msg, where)
    if bands <= 0 or a.shape[0] % bands:
        raise SchemaError(
            f"{where}: snapshot image height {a.shape[0]} is not a multiple of {bands} bands"
        )
    rows = a.shape[0] // bands
    return np.ascontiguousarray(np.moveaxis(a.reshape(bands, rows, a.shape[1]), 0, 2))


# ------------------------------------------------------------------------------ calibration / pose
def camera_calibration(
    intr: PinholeIntrinsics, timestamp_ns: int, frame_id: str
) -> CameraCalibration:
    k = [intr.fx, 0.0, intr.cx, 0.0, intr.fy, intr.cy, 0.0, 0.0, 1.0]
    p = [intr.fx, 0.0, intr.cx, 0.0, 0.0, intr.fy, intr.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return CameraCalibration(
        timestamp=stamp(timestamp_ns),
        frame_id=frame_id,
        width=intr.width,
        height=intr.height,
        distortion_model="plumb_bob",
        D=list(intr.distortion),
        K=k,
        R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
        P=p,
    )


def decode_camera_calibration(msg: CameraCalibration, where: str = "") -> PinholeIntrinsics:
    if len(msg.K) != 9:
        raise SchemaError(f"{where}: CameraCalibration K has {len(msg.K)} values, expected 9")
    k = list(msg.K)
    d = [float(x) for x in msg.D]
    if d and (msg.distortion_model not in ("plumb_bob", "") or len(d) != 5):
        raise SchemaError(
            f"{where}: CameraCalibration distortion {msg.distortion_model!r} with {len(d)} "
            "coefficients; expected plumb_bob (k1, k2, p1, p2, k3)"
        )
    return PinholeIntrinsics(
        int(msg.width),
        int(msg.height),
        k[0],
        k[4],
        k[2],
        k[5],
        tuple(d) if d else (0.0,) * 5,  # type: ignore[arg-type]
    )


def stage_transform(position_mm: float, timestamp_ns: int) -> FrameTransform:
    """Platform frame in the station frame: a platform point q is at q - p Y (conventions.md).
    Translation in metres, as Foxglove expects."""
    ft = FrameTransform(
        timestamp=stamp(timestamp_ns), parent_frame_id="station", child_frame_id="platform"
    )
    ft.translation.y = -position_mm / 1000.0
    ft.rotation.w = 1.0
    return ft


def stage_position_of(msg: FrameTransform) -> float:
    return -msg.translation.y * 1000.0


def holder_transform(
    angle_deg: float, timestamp_ns: int, axis_mm: tuple[float, float, float]
) -> FrameTransform:
    """Holder frame in the station frame: rotation about the vertical axis through ``axis_mm``."""
    a = np.radians(angle_deg)
    c, s = np.cos(a), np.sin(a)
    ax = np.asarray(axis_mm, float)
    t = ax - np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ ax
    ft = FrameTransform(
        timestamp=stamp(timestamp_ns), parent_frame_id="station", child_frame_id="holder"
    )
    ft.translation.x, ft.translation.y, ft.translation.z = (t / 1000.0).tolist()
    ft.rotation.z, ft.rotation.w = float(np.sin(a / 2)), float(np.cos(a / 2))
    return ft


def holder_angle_of(msg: FrameTransform) -> float:
    return float(np.degrees(2 * np.arctan2(msg.rotation.z, msg.rotation.w)))


# ------------------------------------------------------------------------------ log
_WARNING_EVENTS = {"saturation", "safe_state", "device_retry", "dark_check"}
_ERROR_EVENTS = {"fault", "watchdog"}


def event_log(event: dict[str, Any], timestamp_ns: int, capture_id: str) -> Log:
    """A capture event as a ``foxglove.Log`` line: ``event: key=value ...``; an outcome other than
    completed, a device fault or a watchdog is an error or warning, a safe-state problem, a retry or
    saturation a warning, the rest info."""
    name = str(event.get("event", ""))
    rest = {k: v for k, v in event.items() if k not in ("event", "time_ns")}
    text = name + (": " + ", ".join(f"{k}={_short(v)}" for k, v in rest.items()) if rest else "")
    level = Log.Level.INFO
    if name == "outcome" and event.get("outcome") not in (None, "completed"):
        level = Log.Level.ERROR if event.get("outcome") == "failed" else Log.Level.WARNING
    elif name in _ERROR_EVENTS:
        level = Log.Level.ERROR
    elif name in _WARNING_EVENTS:
        level = Log.Level.WARNING
    return Log(
        timestamp=stamp(timestamp_ns), level=level, message=text, name=f"capture {capture_id}"
    )


def _short(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    text = str(v)
    return text if len(text) <= 120 else text[:117] + "..."


def json_bytes(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=True, default=_jsonable).encode()


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
