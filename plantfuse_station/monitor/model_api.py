"""What the capture page's 3-D view reads of a capture's plant model (the ``model`` stage's
``plant_model.glb`` and ``plant_model.ply``): a short description, and one per-vertex quantity
(NDVI or one band) of every model vertex as little-endian float32, read from the binary PLY
through a memory map (one column of a 582-band model, not the whole file)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from processing.export import band_property, scalar_property

GLB_NAME = "plant_model.glb"
PLY_NAME = "plant_model.ply"
SIDECAR_NAME = "plant_model.bands.json"
FIELDS = ("ndvi",)  # the per-vertex scalars the page can colour by, besides the bands


class ModelNotFound(LookupError):
    """The capture has no plant model (the model stage did not run or failed)."""


class BadModelRequest(ValueError):
    """The request names no known field or band; the message says which are."""


def model_info(products_dir: Path) -> dict[str, Any]:
    """The model's files (relative to ``products_dir``), counts, quantity, wavelengths and what
    the page can colour it by; :class:`ModelNotFound` when there is none."""
    glb, side = products_dir / GLB_NAME, products_dir / SIDECAR_NAME
    if not glb.is_file() or not side.is_file() or not (products_dir / PLY_NAME).is_file():
        raise ModelNotFound(f"no plant model in {products_dir.name}")
    try:
        doc = json.loads(side.read_text())
    except (OSError, ValueError) as e:
        raise ModelNotFound(f"{SIDECAR_NAME} unreadable: {e}") from None
    return {
        "glb": GLB_NAME,
        "ply": PLY_NAME,
        "vertices": int(doc.get("points", 0)),
        "faces": int(doc.get("faces", 0)),
        "quantity": doc.get("quantity", ""),
        "unit": doc.get("unit", ""),
        "frame": doc.get("frame", ""),
        "wavelengths_nm": [float(b["wavelength_nm"]) for b in doc.get("bands", [])],
        "fields": [f for f in FIELDS if scalar_property(f) in doc.get("properties", [])],
    }


def model_values(products_dir: Path, field: str | None = None, band: int | None = None) -> bytes:
    """``field`` (a per-vertex scalar, e.g. ``ndvi``) or ``band`` of every model vertex, in
    vertex order, as little-endian float32 bytes."""
    import plyfile

    info = model_info(products_dir)
    if (field is None) == (band is None):
        raise BadModelRequest("give one of field= or band=")
    if field is not None:
        if field not in info["fields"]:
            raise BadModelRequest(f"field {field!r} not in the model; known: {info['fields']}")
        prop = scalar_property(field)
    else:
        assert band is not None
        n = len(info["wavelengths_nm"])
        if not 0 <= band < n:
            raise BadModelRequest(f"band {band} outside 0..{n - 1}")
        prop = band_property(band)
    ply = plyfile.PlyData.read(
        str(products_dir / PLY_NAME),
        mmap="r",
        known_list_len={"face": {"vertex_indices": 3}},  # triangles: fixed size, mapped too
    )
    values = np.asarray(ply["vertex"].data[prop], "<f4")
    return values.tobytes()
