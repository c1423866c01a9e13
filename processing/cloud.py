"""The spectral point cloud handed from fusion/registration to correction, traits and exports."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from drivers.geometry import PinholeIntrinsics, Pose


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
    imaged displaced by ``imaging_shift_mm`` (N, 3), so its station position at
    imaging time (what lamp directions need) is ``points_mm + imaging_shift_mm``, and
    ``view_origin_mm`` is the camera centre relative to that.

    What a later stage reads of a cloud is a typed field (no string keys into ``meta``
    between stages): ``frame`` (:data:`FRAMES`), the depth sensor's pose in the station frame and
    its intrinsics (the lattice's pixel footprint), the depth camera's centre when no pose gives it,
    whether ``view_origin_mm`` is the RGB-D camera centre standing in for the spectral camera's
    (snapshot registration), the dark level already subtracted from ``spectra``, the spectral
    camera's integration time, the plant mask and the correction's per-band flags. ``meta`` is
    provenance only (fusion counts, options, the registration method): reported, never read by
    another stage.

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
    attributes: dict[str, np.ndarray] = field(
        default_factory=dict
    )  # per-point extras (plant mask, leaf id, flags)
    meta: dict[str, Any] = field(default_factory=dict)
    rgb: np.ndarray | None = None  # (N, 3) uint8 display colour; None: pseudo-RGB of the spectra
    # the frame of points_mm: "station", "depth" (the depth sensor's; no station pose known),
    # "camera:rgbd" (the RGB-D camera's), "holder" (a merged multiview model); "" unknown
    frame: str = ""
    depth_pose_station: Pose | None = None  # depth sensor -> station (station-frame clouds)
    depth_intrinsics: PinholeIntrinsics | None = (
        None  # of the organised depth lattice (traits' pixel areas)
    )
    depth_origin_mm: np.ndarray | None = (
        None  # (3,) depth camera centre in the cloud's frame, if no pose gives it
    )
    view_origin_stand_in: bool = (
        False  # view_origin_mm is the RGB-D camera centre, not the spectral camera's
    )
    dark_subtracted_dn: float = 0.0  # DN already taken off ``spectra`` (0: raw camera DN)
    # the capture's own dark frame was taken off ``spectra`` per pixel and band (processing.radiometry;
    # then dark_subtracted_dn is moot), and the white reference's flat field divided out
    dark_frame_subtracted: bool = False
    flat_fielded: bool = False
    integration_ms: float | None = (
        None  # the spectral camera's integration time, when the cloud's source says it
    )
    imaging_shift_mm: np.ndarray | None = (
        None  # (N, 3) pushbroom: platform travel from depth to imaging time
    )
    plant_mask: np.ndarray | None = (
        None  # (N,) bool: the points that are plant, when a stage knows it
    )
    reflectance_flags: np.ndarray | None = (
        None  # (N, B) int: processing.correction's per-point, per-band flags
    )

    def __len__(self) -> int:
        return len(self.points_mm)

    def subset(self, mask: np.ndarray) -> SpectralCloud:
        def sel(a: np.ndarray | None) -> np.ndarray | None:
            if a is None:
                return None
            a = np.asarray(a)
            return a[mask] if a.ndim >= 1 and len(a) == len(self.points_mm) else a

        return replace(
            self,
            points_mm=self.points_mm[mask],
            spectra=self.spectra[mask],
            grid_index=sel(self.grid_index),
            view_origin_mm=sel(self.view_origin_mm),
            normals=sel(self.normals),
            attributes={k: v[mask] for k, v in self.attributes.items()},
            meta=dict(self.meta),
            rgb=sel(self.rgb),
            plant_mask=sel(self.plant_mask),
            reflectance_flags=sel(self.reflectance_flags),
            imaging_shift_mm=sel(self.imaging_shift_mm),
        )
