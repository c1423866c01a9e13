"""Settings types shared by the station file (:mod:`plantfuse_station.config`) and the simulator's
own settings (:mod:`drivers.sim.settings`): the strict pydantic base every section derives from,
and the geometry a station file states for a device (a pose in the station frame, pinhole
intrinsics, the line camera's optics), each turned into the :mod:`drivers.geometry` type it
describes.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator

from drivers.geometry import PinholeIntrinsics, Pose

__all__ = ["IntrinsicsConfig", "LineOptics", "PoseConfig", "Strict", "Vec3"]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


Vec3 = tuple[float, float, float]


class PoseConfig(Strict):
    """Position of the device's optical centre (mm) and extrinsic xyz Euler angles (degrees)
    of its frame (OpenCV camera axes) in the station frame."""

    position_mm: Vec3
    rotation_deg: Vec3 = (0.0, 0.0, 0.0)

    def to_pose(self) -> Pose:
        return Pose.from_euler_deg(self.position_mm, self.rotation_deg)


class IntrinsicsConfig(Strict):
    width: int = Field(ge=2)
    height: int = Field(ge=2)
    hfov_deg: float | None = Field(default=None, gt=0, lt=180)
    vfov_deg: float | None = Field(default=None, gt=0, lt=180)
    fx: float | None = Field(default=None, gt=0)
    fy: float | None = Field(default=None, gt=0)
    cx: float | None = None
    cy: float | None = None

    @model_validator(mode="after")
    def _complete(self) -> IntrinsicsConfig:
        if (self.fx is None or self.fy is None) and (
            self.hfov_deg is None or self.vfov_deg is None
        ):
            raise ValueError("give either fx and fy, or hfov_deg and vfov_deg")
        return self

    def to_intrinsics(self) -> PinholeIntrinsics:
        if self.fx is not None and self.fy is not None:
            cx = self.cx if self.cx is not None else (self.width - 1) / 2
            cy = self.cy if self.cy is not None else (self.height - 1) / 2
            return PinholeIntrinsics(self.width, self.height, self.fx, self.fy, cx, cy)
        base = PinholeIntrinsics.from_fov(self.width, self.height, self.hfov_deg, self.vfov_deg)  # type: ignore[arg-type]
        return PinholeIntrinsics(
            base.width,
            base.height,
            base.fx,
            base.fy,
            self.cx if self.cx is not None else base.cx,
            self.cy if self.cy is not None else base.cy,
        )


class LineOptics(Strict):
    focal_length_px: float = Field(gt=0)
    principal_point_px: float
