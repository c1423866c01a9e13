"""Several pushbroom heads calibrated on one gauge scan, all in one station frame.

The pushbroom paper (000_..., section 3.4) proposes a top and a side hyperspectral camera, "depth
sensors can attach to each hyperspectral camera, using the method proposed in this paper". Each
head is fitted by the one-head gauge calibration (:func:`calibration.gauge_fit.calibrate_gauge`,
section 2.3, Eqs. 1-8) on its own part of one gauge capture that every head sees. The gauge's
corners are known in the platform frame and the stage is the same for every head, so every head's
line-camera pose and depth-sensor pose come out in the same station frame (the gauge / stage frame,
docs/conventions.md); no head-to-head fit is needed, and none is made.

What the common frame is worth is measured, not assumed: the gauge corners that two heads' depth
sensors both measured are carried into the station frame through each head's own calibration
(depth range offset, depth pose) and back to the platform (+ the stage position of the depth
frames); the distances between the two heads' positions of the same corner are the head-to-head
consistency (median, max, RMS, per pair of heads).

The calibration file of a several-head station is the primary head's calibration file as it is
(so one-head readers read the primary head) with ``head`` (its name), ``heads`` (every other head's
calibration, by name, in the same format) and ``head_consistency``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from .model import CalibrationError, PushbroomCalibration

EY = np.array([0.0, 1.0, 0.0])

__all__ = [
    "HeadsCalibration",
    "corner_positions_platform",
    "head_calibration",
    "head_consistency",
]


def corner_positions_platform(
    cal: PushbroomCalibration, depth_stage_position_mm: float, inliers_only: bool = True
) -> dict[tuple[str, int, int], np.ndarray]:
    """Each gauge corner the head's depth sensor measured (its calibration's residual rows with a
    depth point), in the platform frame: depth frame -> range offset removed -> station frame
    (``depth_pose_station``) -> + the stage position of the depth frame along Y."""
    if cal.depth_pose_station is None:
        raise CalibrationError(
            f"calibration of {cal.station_id!r} has no depth_pose_station: the head-to-head "
            "consistency needs each head's depth pose in the station frame (a gauge fit)"
        )
    keys, xyz = [], []
    for row in cal.residuals:
        if row.get("x_mm") is None:
            continue
        if inliers_only and not row.get("depth_inlier", True):
            continue
        keys.append((str(row["plane"]), int(row["i"]), int(row["j"])))
        xyz.append((row["x_mm"], row["y_mm"], row["z_mm"]))
    if not keys:
        return {}
    pts = cal.depth_pose_station.apply(cal.depth_points(np.asarray(xyz, float)))
    pts = pts + float(depth_stage_position_mm) * EY
    return dict(zip(keys, pts))


def head_consistency(
    cals: Mapping[str, PushbroomCalibration], depth_stage_positions_mm: Mapping[str, float]
) -> dict[str, dict[str, float]]:
    """Per pair of heads ``"a/b"``: the gauge corners both heads' depth sensors measured (``n``)
    and the distances between their platform-frame positions (``median_mm``, ``max_mm``,
    ``rms_mm``). A pair with no common corner has ``n`` 0 and NaN distances."""
    corners = {
        name: corner_positions_platform(cal, depth_stage_positions_mm[name])
        for name, cal in cals.items()
    }
    out: dict[str, dict[str, float]] = {}
    for a, b in itertools.combinations(cals, 2):
        common = sorted(set(corners[a]) & set(corners[b]))
        if common:
            d = np.array([np.linalg.norm(corners[a][k] - corners[b][k]) for k in common])
            out[f"{a}/{b}"] = {
                "n": float(len(common)),
                "median_mm": float(np.median(d)),
                "max_mm": float(d.max()),
                "rms_mm": float(np.sqrt(np.mean(d**2))),
            }
        else:
            out[f"{a}/{b}"] = {
                "n": 0.0,
                "median_mm": float("nan"),
                "max_mm": float("nan"),
                "rms_mm": float("nan"),
            }
    return out


@dataclass
class HeadsCalibration:
    """Every head's calibration (the primary head first) and their consistency."""

    heads: dict[str, PushbroomCalibration]
    consistency: dict[str, dict[str, float]] = field(default_factory=dict)

    @property
    def primary(self) -> str:
        return next(iter(self.heads))

    def to_dict(self) -> dict[str, Any]:
        """The primary head's calibration document, with ``head``, ``heads`` (the others) and
        ``head_consistency``."""
        first = self.primary
        d = self.heads[first].to_dict()
        d["head"] = first
        d["heads"] = {n: c.to_dict() for n, c in self.heads.items() if n != first}
        d["head_consistency"] = self.consistency
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "<calibration>") -> HeadsCalibration:
        first = str(d.get("head", "top"))
        heads = {first: PushbroomCalibration.from_dict(dict(d), source)}
        others = d.get("heads") or {}
        if not isinstance(others, dict):
            raise CalibrationError(
                f"{source}: field 'heads' must be an object (head -> calibration)"
            )
        for name, doc in others.items():
            if not isinstance(doc, dict):
                raise CalibrationError(f"{source}: field 'heads.{name}' must be an object")
            heads[str(name)] = PushbroomCalibration.from_dict(doc, f"{source} heads.{name}")
        consistency = d.get("head_consistency") or {}
        return cls(heads, dict(consistency) if isinstance(consistency, dict) else {})


def head_calibration(
    d: Mapping[str, Any], head: str | None, source: str = "<calibration>"
) -> PushbroomCalibration:
    """Head ``head``'s calibration from a calibration document (None, or the primary head's name:
    the document's top level, as for a one-head station). An unknown head is an error naming the
    heads the file has."""
    first = str(d.get("head", "top"))
    if head is None or head == first:
        return PushbroomCalibration.from_dict(dict(d), source)
    others = d.get("heads") or {}
    if not isinstance(others, dict) or head not in others:
        have = [first, *(others if isinstance(others, dict) else [])]
        raise CalibrationError(
            f"{source}: no calibration for head {head!r} (field 'heads.{head}'); the file has "
            f"{have}: run `plantfuse calibrate gauge` for the several-head station"
        )
    doc = others[head]
    if not isinstance(doc, dict):
        raise CalibrationError(f"{source}: field 'heads.{head}' must be an object")
    return PushbroomCalibration.from_dict(doc, f"{source} heads.{head}")
