"""The pushbroom + depth-sensor projection model and its calibration file.

Model (000_..., section 2.3, generalised to 6-DoF and measured stage positions). A point
``P`` measured by the depth sensor (its own frame, mm) while the stage was at ``p_d``:

1. ``Q = R_dc @ P + t_dc``: the point in the line camera's frame at that moment
   (``depth_to_camera``; the paper's Eq. 7 is the special case ``R_dc = diag(1, 1, -1)``-like
   axis alignment with a pure offset);
2. the platform carries the point by ``m`` per mm of stage travel (``platform_motion_camera``,
   a unit vector in the camera frame), so at stage position ``p`` it is at ``Q + (p - p_d) m``;
3. it is imaged when it crosses the view plane ``y = 0``: ``p* = p_d - Q_y / m_y``;
4. across the line, perspective (Eq. 1 with the principal point of Fig. 5):
   ``v = f X_x / X_z + c_v`` with ``X = Q + (p* - p_d) m``;
5. along the scan, ``u`` is the line whose measured stage position is ``p*`` (interpolated in
   the recorded per-line positions). With constant speed this is Eq. 2, ``u = y / s``, where
   ``s`` is the scan step in mm per line (the paper calls it "scanning speed"; its Eq. 3, 8 and
   11 swap the roles of ``f`` and ``s`` -- ``u`` is divided by ``s``, ``v`` uses ``f``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from drivers.geometry import PinholeIntrinsics, Pose


class CalibrationError(ValueError):
    """A calibration file or fit is unusable; the message names the field or reason."""


@dataclass
class PushbroomCalibration:
    station_id: str
    focal_length_px: float
    principal_point_px: float
    scan_step_mm: float
    depth_to_camera: Pose
    platform_motion_camera: np.ndarray
    line_pixels: int
    rms_u_px: float = float("nan")
    rms_v_px: float = float("nan")
    residuals: list[dict[str, Any]] = field(default_factory=list)
    per_plane: dict[str, dict[str, float]] = field(default_factory=dict)
    camera_pose_station: Pose | None = (
        None  # camera -> station, when the fit knows the station frame
    )
    depth_pose_station: Pose | None = None  # depth sensor -> station
    depth_intrinsics: PinholeIntrinsics | None = None
    model: str = "full"  # "full" (6-DoF) or "axis_aligned" (000_...'s constrained model)
    # the lens's across-track radial distortion (k1, k2): v = f x (1 + k1 x^2 + k2 x^4) + c_v
    across_track_distortion: tuple[float, float] = (0.0, 0.0)
    # standard uncertainties of the fitted quantities (calibration.uncertainty.gauge_uncertainty)
    uncertainty: dict[str, Any] = field(default_factory=dict)
    # the depth sensor's z-depth offset measured on the gauge (calibration.depth_range): depth-frame
    # points are corrected by it (depth_points) before the depth pose and depth_to_camera apply
    depth_range_offset_mm: float = 0.0
    created_utc: str = field(
        default_factory=lambda: datetime.now(timezone.utc).isoformat(timespec="seconds")
    )
    source: str = ""
    software_version: str = ""

    # ---------------------------------------------------------------- projection
    def depth_points(self, points_depth: np.ndarray) -> np.ndarray:
        """Depth-frame points (..., 3) as measured, with the calibrated range offset removed: the
        points the depth pose and ``depth_to_camera`` were fitted for."""
        from .depth_range import correct_range

        return correct_range(points_depth, self.depth_range_offset_mm)

    def project(
        self, points_depth: np.ndarray, depth_stage_position_mm: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Project depth-sensor points (N, 3) to the stage position ``p*`` at which each is
        imaged, and ``v`` (pixels across the line). Returns ``(p_star_mm, v_px, x_cam)``;
        ``x_cam`` (N, 3) is the point in the camera frame at imaging time."""
        m = np.asarray(self.platform_motion_camera, float)
        q = self.depth_to_camera.apply(np.asarray(points_depth, float))
        dp = -q[:, 1] / m[1]
        x = q + dp[:, None] * m
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            xn = x[:, 0] / x[:, 2]
            k1, k2 = self.across_track_distortion
            if k1 or k2:
                xn = xn * (1.0 + xn * xn * (k1 + k2 * xn * xn))
            v = self.focal_length_px * xn + self.principal_point_px
        return depth_stage_position_mm + dp, v, x

    def u_from_positions(
        self,
        p_star_mm: np.ndarray,
        line_positions_mm: np.ndarray | None,
        first_line_position_mm: float | None = None,
    ) -> np.ndarray:
        """Line coordinate ``u`` of stage positions: interpolated in the recorded per-line
        positions (must be monotonic), or ``(p - p_0) / scan_step`` without them. NaN outside
        the scan."""
        p = np.asarray(p_star_mm, float)
        if line_positions_mm is None:
            if first_line_position_mm is None:
                raise CalibrationError(
                    "u needs the recorded line positions or the first line's position"
                )
            return (p - first_line_position_mm) / self.scan_step_mm
        pos = np.asarray(line_positions_mm, float)
        idx = np.arange(len(pos), dtype=float)
        if len(pos) > 1 and pos[-1] < pos[0]:
            pos, idx = pos[::-1], idx[::-1]
        if np.any(np.diff(pos) <= 0):
            raise CalibrationError("recorded line positions are not strictly monotonic")
        return np.interp(p, pos, idx, left=np.nan, right=np.nan)

    def camera_centre_station(self) -> np.ndarray | None:
        return None if self.camera_pose_station is None else self.camera_pose_station.translation

    # ---------------------------------------------------------------- file
    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "kind": "pushbroom",
            "station_id": self.station_id,
            "created_utc": self.created_utc,
            "model": self.model,
            "focal_length_px": self.focal_length_px,
            "principal_point_px": self.principal_point_px,
            "scan_step_mm": self.scan_step_mm,
            "line_pixels": self.line_pixels,
            "depth_to_camera": self.depth_to_camera.to_dict(),
            "platform_motion_camera": np.asarray(self.platform_motion_camera, float).tolist(),
            "rms_u_px": self.rms_u_px,
            "rms_v_px": self.rms_v_px,
            "per_plane": self.per_plane,
            "residuals": self.residuals,
            "source": self.source,
            "software_version": self.software_version,
        }
        if any(self.across_track_distortion):  # files of pinhole fits stay as they were
            d["across_track_distortion"] = [float(k) for k in self.across_track_distortion]
        if self.uncertainty:
            d["uncertainty"] = self.uncertainty
        if self.depth_range_offset_mm:  # files without a measured offset stay as they were
            d["depth_range_offset_mm"] = float(self.depth_range_offset_mm)
        if self.camera_pose_station is not None:
            d["camera_pose_station"] = self.camera_pose_station.to_dict()
        if self.depth_pose_station is not None:
            d["depth_pose_station"] = self.depth_pose_station.to_dict()
        if self.depth_intrinsics is not None:
            d["depth_intrinsics"] = self.depth_intrinsics.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "<calibration>") -> PushbroomCalibration:
        def need(key: str, kind: type | tuple = (int, float)) -> Any:
            if key not in d:
                raise CalibrationError(f"{source}: missing field {key!r}")
            value = d[key]
            if not isinstance(value, kind) or isinstance(value, bool):
                raise CalibrationError(f"{source}: field {key!r} has the wrong type ({value!r})")
            return value

        if d.get("kind", "pushbroom") != "pushbroom":
            raise CalibrationError(
                f"{source}: field 'kind' is {d.get('kind')!r}, expected 'pushbroom'"
            )
        f = float(need("focal_length_px"))
        if not np.isfinite(f) or f <= 0:
            raise CalibrationError(f"{source}: field 'focal_length_px' must be positive (got {f})")
        step = float(need("scan_step_mm"))
        if not np.isfinite(step) or step <= 0:
            raise CalibrationError(f"{source}: field 'scan_step_mm' must be positive (got {step})")
        m = np.asarray(need("platform_motion_camera", list), float)
        if (
            m.shape != (3,)
            or not np.all(np.isfinite(m))
            or abs(np.linalg.norm(m) - 1) > 1e-3
            or abs(m[1]) < 1e-3
        ):
            raise CalibrationError(
                f"{source}: field 'platform_motion_camera' must be a unit 3-vector "
                f"with a non-zero y component (got {m.tolist()})"
            )

        def parsed(key: str, parse: Any, required: bool = False) -> Any:
            if key not in d and not required:
                return None
            value = need(key, dict)
            try:
                return parse(value)
            except KeyError as e:
                raise CalibrationError(f"{source}: field {key!r} lacks {e.args[0]!r}") from None
            except (ValueError, TypeError) as e:
                raise CalibrationError(f"{source}: field {key!r} is malformed: {e}") from None

        d2c = parsed("depth_to_camera", Pose.from_dict, required=True)
        cam = parsed("camera_pose_station", Pose.from_dict)
        dep = parsed("depth_pose_station", Pose.from_dict)
        intr = parsed("depth_intrinsics", PinholeIntrinsics.from_dict)
        dist = d.get("across_track_distortion", [0.0, 0.0])
        offset = d.get("depth_range_offset_mm", 0.0)
        if (
            isinstance(offset, bool)
            or not isinstance(offset, (int, float))
            or not np.isfinite(offset)
        ):
            raise CalibrationError(
                f"{source}: field 'depth_range_offset_mm' must be a finite number (got {offset!r})"
            )
        if (
            not isinstance(dist, list)
            or len(dist) != 2
            or not all(isinstance(k, (int, float)) and np.isfinite(k) for k in dist)
        ):
            raise CalibrationError(
                f"{source}: field 'across_track_distortion' must be [k1, k2] (got {dist!r})"
            )
        return cls(
            station_id=str(need("station_id", str)),
            focal_length_px=f,
            principal_point_px=float(need("principal_point_px")),
            scan_step_mm=step,
            depth_to_camera=d2c,
            platform_motion_camera=m / np.linalg.norm(m),
            line_pixels=int(need("line_pixels", int)),
            rms_u_px=float(d.get("rms_u_px", float("nan"))),
            rms_v_px=float(d.get("rms_v_px", float("nan"))),
            residuals=list(d.get("residuals", [])),
            per_plane=dict(d.get("per_plane", {})),
            camera_pose_station=cam,
            depth_pose_station=dep,
            depth_intrinsics=intr,
            model=str(d.get("model", "full")),
            created_utc=str(d.get("created_utc", "")),
            source=str(d.get("source", "")),
            software_version=str(d.get("software_version", "")),
            across_track_distortion=(float(dist[0]), float(dist[1])),
            uncertainty=dict(d.get("uncertainty") or {}),
            depth_range_offset_mm=float(offset),
        )

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        tmp.replace(path)
        return path


def check_optics(
    cal: PushbroomCalibration,
    *,
    line_pixels: int | None = None,
    depth_intrinsics: PinholeIntrinsics | None = None,
    focal_length_px: float | None = None,
    rel_tol: float = 0.2,
    source: str = "<calibration>",
) -> None:
    """Refuse a calibration made for other optics than the station has now.

    Pixel counts and depth image size must match exactly (another sensor or sensor mode).
    Focal lengths and principal points are compared with a relative tolerance ``rel_tol``:
    the station config holds nominal values and a fit differs from them a little, while another
    lens or sensor model differs by far more than 20 %. Raises :class:`CalibrationError` naming
    the calibration field, both values and the config field it was checked against.
    """

    def bad(field_name: str, have: Any, want: Any, cfg_field: str) -> CalibrationError:
        return CalibrationError(
            f"{source}: field {field_name!r} is {have!r} in the calibration but the station "
            f"has {want!r} ({cfg_field}); it was made for other optics"
        )

    if line_pixels is not None and cal.line_pixels != line_pixels:
        raise bad("line_pixels", cal.line_pixels, line_pixels, "devices.line_camera.pixels")
    if (
        focal_length_px is not None
        and abs(cal.focal_length_px - focal_length_px) > rel_tol * focal_length_px
    ):
        raise bad(
            "focal_length_px",
            cal.focal_length_px,
            focal_length_px,
            "devices.line_camera.optics.focal_length_px",
        )
    if (
        line_pixels is not None
        and not -0.5 * line_pixels <= cal.principal_point_px <= 1.5 * line_pixels
    ):
        raise CalibrationError(
            f"{source}: field 'principal_point_px' ({cal.principal_point_px}) is far outside "
            f"a {line_pixels}-pixel line"
        )
    if depth_intrinsics is not None and cal.depth_intrinsics is not None:
        have, want = cal.depth_intrinsics, depth_intrinsics
        for name in ("width", "height"):
            if getattr(have, name) != getattr(want, name):
                raise bad(
                    f"depth_intrinsics.{name}",
                    getattr(have, name),
                    getattr(want, name),
                    f"devices.depth.intrinsics.{name}",
                )
        for name, scale in (
            ("fx", want.fx),
            ("fy", want.fy),
            ("cx", want.width),
            ("cy", want.height),
        ):
            h, w = getattr(have, name), getattr(want, name)
            if not np.isfinite(h) or abs(h - w) > rel_tol * scale:
                raise bad(f"depth_intrinsics.{name}", h, w, f"devices.depth.intrinsics.{name}")


def load_calibration(
    path: str | Path,
    station_id: str | None = None,
    *,
    line_pixels: int | None = None,
    depth_intrinsics: PinholeIntrinsics | None = None,
    focal_length_px: float | None = None,
) -> PushbroomCalibration:
    """Load a pushbroom calibration; refuses a corrupt file, one from another station, and
    (when the station's optics are given, see :func:`check_optics`) one for other optics."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise CalibrationError(f"{path}: cannot read calibration: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise CalibrationError(f"{path}: not a text file (byte {e.start} is not UTF-8)") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise CalibrationError(
            f"{path}: not valid JSON at line {e.lineno}, column {e.colno} (byte {e.pos}): {e.msg}"
        ) from None
    if not isinstance(data, dict):
        raise CalibrationError(f"{path}: expected a JSON object")
    cal = PushbroomCalibration.from_dict(data, str(path))
    if station_id is not None and cal.station_id != station_id:
        raise CalibrationError(
            f"{path}: calibration is for station {cal.station_id!r}, "
            f"not {station_id!r}; refusing to use it"
        )
    check_optics(
        cal,
        line_pixels=line_pixels,
        depth_intrinsics=depth_intrinsics,
        focal_length_px=focal_length_px,
        source=str(path),
    )
    return cal


def station_optics(cfg: Any) -> dict[str, Any]:
    """The keyword arguments of :func:`load_calibration`/:func:`check_optics` for a station
    config (``plantfuse_station.config.StationConfig``, duck-typed to keep this module free of
    the daemon): ``load_calibration(path, cfg.station_id, **station_optics(cfg))``."""
    d = cfg.devices
    out: dict[str, Any] = {"depth_intrinsics": d.depth.intrinsics.to_intrinsics()}
    if d.line_camera is not None:
        out["line_pixels"] = d.line_camera.pixels
        out["focal_length_px"] = d.line_camera.optics.focal_length_px
    return out
