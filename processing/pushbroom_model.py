"""What fusion needs of a pushbroom station's geometric calibration (000_..., section 2.3): the
projection of depth points to the stage position and across-line pixel at which the line camera
images them, and the line coordinate of a stage position.

A structural type: :class:`calibration.model.PushbroomCalibration` (the fitted model, its file
format and its checks) provides it, and fusion depends on this interface only, so processing
needs nothing from the calibration package above it.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from drivers.geometry import Pose

__all__ = ["PushbroomModel"]


class PushbroomModel(Protocol):
    """A calibrated pushbroom camera model, as fusion uses it."""

    @property
    def station_id(self) -> str: ...

    @property
    def model(self) -> str:
        """The model's name ("full" or "axis_aligned")."""

    @property
    def focal_length_px(self) -> float: ...

    @property
    def scan_step_mm(self) -> float: ...

    @property
    def line_pixels(self) -> int: ...

    @property
    def depth_to_camera(self) -> Pose: ...

    @property
    def platform_motion_camera(self) -> np.ndarray: ...

    @property
    def depth_pose_station(self) -> Pose | None: ...

    def depth_points(self, points_depth: np.ndarray) -> np.ndarray:
        """Depth-frame points (..., 3) as measured, with the calibrated range offset of the depth
        sensor removed: the points the depth pose and ``depth_to_camera`` hold for."""

    def project(
        self, points_depth: np.ndarray, depth_stage_position_mm: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Depth-sensor points (N, 3) -> ``(p_star_mm, v_px, x_cam)``: the stage position at which
        each is imaged, its across-line pixel and the point in the camera frame then."""

    def u_from_positions(
        self,
        p_star_mm: np.ndarray,
        line_positions_mm: np.ndarray | None,
        first_line_position_mm: float | None = None,
    ) -> np.ndarray:
        """The line coordinate ``u`` of stage positions (NaN outside the scan)."""
