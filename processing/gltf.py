"""A triangle mesh with vertex colours as binary glTF 2.0 (``.glb``), written to the layout of the
Khronos glTF 2.0 specification (section 4.4, "GLB File Format Specification").

The file is a 12-byte header (magic ``glTF``, version 2, total length), a JSON chunk (padded
with spaces to 4 bytes) and a BIN chunk (padded with zeros): one buffer holding, one buffer view
each, ``POSITION`` (float32 VEC3, with the ``min``/``max`` the specification requires),
``NORMAL`` (float32 VEC3, unit), ``COLOR_0`` (normalised uint8 VEC4, so every vertex attribute's
stride is a multiple of 4) and the triangle indices (uint16, or uint32 past 65,535 vertices).
Application-specific attributes (names starting with ``_``, specification 3.7.2.1) are float32
SCALAR: ``_SOURCE_VERTEX`` ties each vertex to the plant model's vertex whose bands it shows
(float32 holds integers exactly to 2^24).

glTF's unit is the metre and its up axis +Y; the station's are the millimetre and +Z. Positions
are written in metres in the station's axes, and the one node rotates them -90 deg about X, so
that a glTF viewer shows the plant upright.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path
from typing import Any

import numpy as np

GLB_MAGIC = 0x46546C67  # "glTF"
CHUNK_JSON = 0x4E4F534A  # "JSON"
CHUNK_BIN = 0x004E4942  # "BIN\0"
FLOAT, UNSIGNED_BYTE, UNSIGNED_SHORT, UNSIGNED_INT = 5126, 5121, 5123, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
TRIANGLES = 4
Z_UP_TO_Y_UP = [-(0.5**0.5), 0.0, 0.0, 0.5**0.5]  # quaternion (x, y, z, w): -90 deg about X


class GltfError(ValueError):
    """The mesh cannot be written as glTF; the message names the array."""


def _pad(data: bytes, fill: bytes) -> bytes:
    return data + fill * (-len(data) % 4)


def glb_bytes(
    positions_mm: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray | None = None,
    rgb: np.ndarray | None = None,
    attributes: dict[str, np.ndarray] | None = None,
    extras: dict[str, Any] | None = None,
) -> bytes:
    """The GLB file of one triangle mesh (see the module's docstring). ``attributes``: more
    per-vertex float32 scalars, named ``_NAME``; ``extras``: JSON stored in the asset's
    ``extras``."""
    pos = np.asarray(positions_mm, np.float64)
    tri = np.asarray(faces)
    n = len(pos)
    if pos.ndim != 2 or pos.shape[1] != 3 or n == 0:
        raise GltfError(f"positions have shape {pos.shape}, expected (V > 0, 3)")
    if tri.ndim != 2 or tri.shape[1] != 3 or len(tri) == 0:
        raise GltfError(f"faces have shape {tri.shape}, expected (F > 0, 3)")
    if tri.min() < 0 or tri.max() >= n:
        raise GltfError(f"face indices span {tri.min()}..{tri.max()}, outside 0..{n - 1}")
    if not np.all(np.isfinite(pos)):
        raise GltfError("positions are not all finite")
    blobs: list[bytes] = []
    views: list[dict[str, Any]] = []
    accessors: list[dict[str, Any]] = []

    def add(
        data: np.ndarray, ctype: int, kind: str, target: int, **acc: Any
    ) -> int:  # one buffer view and accessor per array
        raw = np.ascontiguousarray(data).tobytes()
        offset = sum(len(b) for b in blobs)
        blobs.append(_pad(raw, b"\0"))
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(raw), "target": target})
        accessors.append(
            {
                "bufferView": len(views) - 1,
                "componentType": ctype,
                "count": len(data),
                "type": kind,
                **acc,
            }
        )
        return len(accessors) - 1

    p32 = (pos / 1000.0).astype("<f4")
    attrs = {
        "POSITION": add(
            p32,
            FLOAT,
            "VEC3",
            ARRAY_BUFFER,
            min=[float(x) for x in p32.min(0)],
            max=[float(x) for x in p32.max(0)],
        )
    }
    if normals is not None:
        nrm = np.asarray(normals, np.float64)
        if nrm.shape != pos.shape:
            raise GltfError(f"normals have shape {nrm.shape}, positions {pos.shape}")
        length = np.linalg.norm(nrm, axis=1)
        unit = np.where(length[:, None] > 0, nrm / np.maximum(length, 1e-12)[:, None], [0, 0, 1])
        attrs["NORMAL"] = add(unit.astype("<f4"), FLOAT, "VEC3", ARRAY_BUFFER)
    if rgb is not None:
        col = np.asarray(rgb)
        if col.shape != pos.shape:
            raise GltfError(f"rgb has shape {col.shape}, positions {pos.shape}")
        rgba = np.concatenate([col.astype(np.uint8), np.full((n, 1), 255, np.uint8)], 1)
        attrs["COLOR_0"] = add(rgba, UNSIGNED_BYTE, "VEC4", ARRAY_BUFFER, normalized=True)
    for name, values in (attributes or {}).items():
        if not name.startswith("_"):
            raise GltfError(f"attribute {name!r}: application-specific names start with '_'")
        v = np.asarray(values, "<f4")
        if v.shape != (n,):
            raise GltfError(f"attribute {name!r} has shape {v.shape}, expected ({n},)")
        attrs[name] = add(v, FLOAT, "SCALAR", ARRAY_BUFFER)
    itype, idt = (UNSIGNED_SHORT, "<u2") if n <= 0xFFFF else (UNSIGNED_INT, "<u4")
    idx = tri.astype(idt).ravel()
    indices = add(
        idx,
        itype,
        "SCALAR",
        ELEMENT_ARRAY_BUFFER,
        min=[int(idx.min())],
        max=[int(idx.max())],
    )
    binary = b"".join(blobs)
    doc = {
        "asset": {"version": "2.0", "generator": "plantfuse-station", "extras": extras or {}},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "plant", "rotation": Z_UP_TO_Y_UP}],
        "meshes": [
            {
                "name": "plant",
                "primitives": [{"attributes": attrs, "indices": indices, "mode": TRIANGLES}],
            }
        ],
        "buffers": [{"byteLength": len(binary)}],
        "bufferViews": views,
        "accessors": accessors,
    }
    js = _pad(json.dumps(doc, separators=(",", ":")).encode("utf-8"), b" ")
    total = 12 + 8 + len(js) + 8 + len(binary)
    return b"".join(
        [
            struct.pack("<III", GLB_MAGIC, 2, total),
            struct.pack("<II", len(js), CHUNK_JSON),
            js,
            struct.pack("<II", len(binary), CHUNK_BIN),
            binary,
        ]
    )


def write_glb(path: str | Path, data: bytes) -> Path:
    """Write GLB bytes atomically (a ``.tmp`` file renamed into place)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return path
