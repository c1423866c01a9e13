"""The spectral point cloud handed from fusion/registration to correction, traits and exports."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class SpectralCloud:
    """Points with one spectrum each, in the station frame (mm).

    ``grid_index`` (N, 2) gives each point's (row, col) in the organised depth image it came
    from (``grid_shape``), so neighbourhood operations (3x3 normals, 001_...) can use the image
    lattice. ``view_origin_mm`` (N, 3) is where the spectral camera was, relative to the point's
    station position at the moment the point was imaged (pushbroom: varies per point, since the
    platform moves; snapshot: the camera centre). ``spectra`` are DN (or reflectance after
    correction, then ``quantity == "reflectance"``).

    Pushbroom clouds (:mod:`processing.fusion`) are rigid: ``points_mm`` is where the points
    were when the depth was taken (stage at ``meta["depth_stage_position_mm"]``); each point was
    imaged displaced by ``attributes["imaging_shift_mm"]`` (N, 3), so its station position at
    imaging time (what lamp directions need) is ``points_mm + imaging_shift_mm``, and
    ``view_origin_mm`` is the camera centre relative to that. ``meta["frame"]`` is "station" or
    "depth" (no station pose in the calibration).

    ``rgb`` (N, 3) uint8: the colour every export shows (PLY ``red green blue``, the products
    MCAP's ``foxglove.PointCloud``); a stage sets it where it has a better colour than the
    pseudo-RGB of the spectra (:func:`processing.export.cloud_rgb`), e.g. the RGB-D frame's.
    """

    points_mm: np.ndarray  # (N, 3) float, station frame (pushbroom: at depth time, see above)
    spectra: np.ndarray  # (N, B) float32
    wavelengths_nm: np.ndarray  # (B,)
    grid_index: np.ndarray | None = None  # (N, 2) int
    grid_shape: tuple[int, int] | None = None
    view_origin_mm: np.ndarray | None = None  # (N, 3) or (3,)
    normals: np.ndarray | None = None  # (N, 3)
    quantity: str = "dn"
    view_id: int = 0
    attributes: dict[str, np.ndarray] = field(default_factory=dict)  # per-point extras (plant mask, leaf id, flags)
    meta: dict[str, Any] = field(default_factory=dict)
    rgb: np.ndarray | None = None  # (N, 3) uint8 display colour; None: pseudo-RGB of the spectra

    def __len__(self) -> int:
        return len(self.points_mm)

    def subset(self, mask: np.ndarray) -> SpectralCloud:
        def sel(a: np.ndarray | None) -> np.ndarray | None:
            if a is None:
                return None
            a = np.asarray(a)
            return a[mask] if a.ndim >= 1 and len(a) == len(self.points_mm) else a

        return SpectralCloud(self.points_mm[mask], self.spectra[mask], self.wavelengths_nm, sel(self.grid_index),
                             self.grid_shape, sel(self.view_origin_mm), sel(self.normals), self.quantity,
                             self.view_id, {k: v[mask] for k, v in self.attributes.items()}, dict(self.meta),
                             sel(self.rgb))
