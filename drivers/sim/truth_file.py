"""The simulator's truth of one capture as files, for scorers outside the station
(``plantfuse sim truth CAPTURE.mcap --out DIR``; format in docs/simulation.md).

``DIR/truth.json`` holds the true leaves (id, one-sided area, inclination, normal, area-weighted
centroid in the platform and station frames, drawn shape, PROSPECT-D biochemistry and the
reflectance at the capture's bands) and the true station geometry (depth sensor, spectral camera,
lamps, carrier poses); ``DIR/leaves/leaf<id>.ply`` is each leaf's true mesh (platform frame, mm).
:func:`read_truth` reads it back. Only the simulator, tests and benchmarks may call this module:
processing never reads the truth (tests/test_truth_apart.py).

Frames: ``platform`` is the carrier's own frame (the plant stands in it); ``station`` is the
station frame (X across the scan line, Y along the stage travel, Z up). On a pushbroom station
``station = platform`` moved by ``(0, -p, 0)`` with ``p`` the stage position, the one of the depth
frame giving ``centroid_station_mm`` (the traits' centroids are at that position); on a snapshot
station each view's holder rotation about ``holder_axis_mm`` gives its own pose, and
``centroid_station_mm`` is the plant at view 0 (holder angle of view 0, the frame the multiview
model is merged in).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.geometry import PinholeIntrinsics, Pose

from .configure import simulation_of
from .leaf_optics import LeafBiochemistry, parse_name, reflectance
from .scene import Scene, SceneObject
from .truth import station_truth

FORMAT = "plantfuse.sim_truth"
VERSION = "1.0.0"
TRUTH_JSON = "truth.json"


# ------------------------------------------------------------------------------ leaves
def _triangle_geometry(obj: SceneObject) -> tuple[np.ndarray, np.ndarray]:
    v = obj.vertices[obj.triangles]
    cross = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    return 0.5 * np.linalg.norm(cross, axis=1), v.mean(axis=1)


def leaf_record(
    obj: SceneObject, platform_to_station: Pose, wavelengths_nm: np.ndarray | None
) -> dict[str, Any]:
    """One true leaf: area (one side of the mesh), plane and inclination as ``Scene.leaf_truth``
    defines them, area-weighted centroid, and its optics when the leaf is a PROSPECT-D leaf."""
    area, centres = _triangle_geometry(obj)
    centroid = (centres * area[:, None]).sum(0) / area.sum()
    normal = obj.plane_normal()
    rec: dict[str, Any] = {
        "leaf_id": int(obj.leaf_id),
        "name": obj.name,
        "area_cm2": float(area.sum() / 100.0),
        "inclination_deg": float(np.degrees(np.arccos(np.clip(normal[2], -1.0, 1.0)))),
        "normal": [float(x) for x in normal],
        "centroid_platform_mm": [float(x) for x in centroid],
        "centroid_station_mm": [float(x) for x in platform_to_station.apply(centroid[None])[0]],
        "bbox_platform_mm": [
            [float(x) for x in obj.vertices.min(0)],
            [float(x) for x in obj.vertices.max(0)],
        ],
        "mesh": f"leaves/leaf{obj.leaf_id}.ply",
        "vertices": int(len(obj.vertices)),
        "triangles": int(len(obj.triangles)),
        "spectrum": obj.material.spectrum,
        "biochemistry": None,
        "reflectance": None,
    }
    try:
        bio: LeafBiochemistry | None = parse_name(obj.material.spectrum)
    except ValueError:
        bio = None  # a fixed material spectrum (the default plant's "leaf"), not a PROSPECT-D leaf
    if bio is not None:
        rec["biochemistry"] = {
            "n": bio.n,
            "cab_ug_cm2": bio.cab,
            "car_ug_cm2": bio.car,
            "ant_ug_cm2": bio.ant,
            "cw_cm": bio.cw,
            "cm_g_cm2": bio.cm,
        }
        if wavelengths_nm is not None:
            rec["reflectance"] = [float(x) for x in reflectance(bio, wavelengths_nm)]
    return rec


def _draw_shapes(cfg: Any, plant_id: str) -> list[dict[str, float]] | None:
    """The generated plant's drawn leaf shapes (``simulation.plants: per_id``), else None."""
    sim = simulation_of(cfg)
    if sim.scene != "plant" or getattr(sim, "plants", "fixed") != "per_id":
        return None
    from .plants import draw_plant, plant_seed

    draw = draw_plant(plant_seed(sim.seed, plant_id))
    return [
        {
            "length_mm": d.length_mm,
            "width_mm": d.width_mm,
            "inclination_drawn_deg": d.inclination_deg,
            "azimuth_deg": float(d.azimuth_deg % 360.0),
            "cupping_mm": d.cupping_mm,
            "arch_mm": d.arch_mm,
            "base_height_mm": d.base_height_mm,
        }
        for d in draw.leaves
    ]


def write_ply_mesh(path: Path, vertices: np.ndarray, triangles: np.ndarray) -> Path:
    """A binary little-endian PLY triangle mesh (``vertex`` x y z float32, ``face`` vertex_indices)."""
    from plyfile import PlyData, PlyElement

    v = np.empty(len(vertices), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    v["x"], v["y"], v["z"] = (np.asarray(vertices, float)[:, k] for k in range(3))
    f = np.empty(len(triangles), dtype=[("vertex_indices", "i4", (3,))])
    f["vertex_indices"] = np.asarray(triangles, np.int32)
    tmp = path.with_name(f".{path.name}.tmp")
    PlyData(
        [PlyElement.describe(v, "vertex"), PlyElement.describe(f, "face")],
        text=False,
        comments=["plantfuse sim truth: one leaf, platform frame, mm"],
    ).write(str(tmp))
    os.replace(tmp, path)
    return path


# ------------------------------------------------------------------------------ station
def _pose(p: Pose | None) -> dict[str, Any] | None:
    if p is None:
        return None
    return {
        "matrix": np.asarray(p.matrix(), float).tolist(),
        "position_mm": [float(x) for x in p.translation],
    }


def _intrinsics(i: PinholeIntrinsics | None) -> dict[str, Any] | None:
    if i is None:
        return None
    return {
        "width": int(i.width),
        "height": int(i.height),
        "fx": float(i.fx),
        "fy": float(i.fy),
        "cx": float(i.cx),
        "cy": float(i.cy),
        "distortion": [float(x) for x in i.distortion],
    }


def station_record(cfg: Any) -> dict[str, Any]:
    """The true station geometry (drivers/sim/truth.py): what a calibration should find."""
    t = station_truth(cfg)
    out: dict[str, Any] = {
        "station_id": cfg.station_id,
        "family": cfg.family,
        "depth": {
            "pose_station": _pose(t.depth_pose),
            "intrinsics": _intrinsics(t.depth_intrinsics),
        },
        "lamps_mm": {k: [float(x) for x in v] for k, v in t.lamps.items()},
        "line_camera": None,
        "snapshot_camera": None,
        "holder_axis_mm": None,
    }
    if t.line_camera_pose is not None and t.line_camera_optics is not None:
        o = t.line_camera_optics
        out["line_camera"] = {
            "pose_station": _pose(t.line_camera_pose),
            "pixels": int(o.pixels),
            "focal_length_px": float(o.focal_length_px),
            "principal_point_px": float(o.principal_point_px),
            "k1": float(o.k1),
            "k2": float(o.k2),
        }
    if t.snapshot_pose is not None:
        out["snapshot_camera"] = {
            "pose_station": _pose(t.snapshot_pose),
            "intrinsics": _intrinsics(t.snapshot_intrinsics),
        }
    if cfg.devices.rotation is not None:
        out["holder_axis_mm"] = [float(x) for x in cfg.devices.rotation.axis_position_mm]
    return out


def carrier_poses(
    cfg: Any, depth_stage_position_mm: float | None, view_angles_deg: list[float]
) -> tuple[Pose, list[dict[str, Any]]]:
    """Platform -> station at the depth frame (pushbroom) or view 0 (snapshot), and per view."""
    if cfg.family == "pushbroom":
        p = 0.0 if depth_stage_position_mm is None else float(depth_stage_position_mm)
        at_depth = Pose(np.eye(3), np.array([0.0, -p, 0.0]))
        return at_depth, [
            {
                "view": 0,
                "stage_position_mm": depth_stage_position_mm,
                "platform_to_station": np.asarray(at_depth.matrix(), float).tolist(),
            }
        ]
    axis = (
        np.asarray(cfg.devices.rotation.axis_position_mm, float)
        if cfg.devices.rotation is not None
        else np.zeros(3)
    )
    views = []
    poses = []
    for k, angle in enumerate(view_angles_deg or [0.0]):
        a = np.radians(angle)
        rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        pose = Pose(rz, axis - rz @ axis)
        poses.append(pose)
        views.append(
            {
                "view": k,
                "holder_angle_deg": float(angle),
                "platform_to_station": np.asarray(pose.matrix(), float).tolist(),
            }
        )
    return poses[0], views


# ------------------------------------------------------------------------------ write / read
def plant_scene_of(cfg: Any, plant_id: str) -> Scene:
    """The scene the simulator put in front of the station for ``plant_id``."""
    from .world import SimWorld

    world = SimWorld.from_config(cfg)
    world.present_plant(plant_id)
    return world.scene


def write_truth(
    cfg: Any,
    plant_id: str,
    out_dir: str | Path,
    *,
    capture_id: str = "",
    depth_stage_position_mm: float | None = None,
    view_angles_deg: list[float] | None = None,
    wavelengths_nm: np.ndarray | None = None,
) -> Path:
    """Write ``truth.json`` and the leaf meshes of a simulated capture into ``out_dir``; returns
    the ``truth.json`` path. ``cfg`` is the capture's recorded station config."""
    if not cfg.is_simulated:
        raise ValueError(
            f"station {cfg.station_id!r} is not simulated: it has no simulator's truth"
        )
    out = Path(out_dir)
    (out / "leaves").mkdir(parents=True, exist_ok=True)
    sim = simulation_of(cfg)
    scene = plant_scene_of(cfg, plant_id)
    at_depth, views = carrier_poses(cfg, depth_stage_position_mm, list(view_angles_deg or []))
    wl = None if wavelengths_nm is None else np.asarray(wavelengths_nm, float)
    leaves = [leaf_record(obj, at_depth, wl) for obj in scene.leaves()]
    shapes = _draw_shapes(cfg, plant_id)
    if shapes is not None and len(shapes) == len(leaves):
        for rec, shape in zip(leaves, shapes):
            rec["drawn"] = shape
    for obj in scene.leaves():
        write_ply_mesh(out / "leaves" / f"leaf{obj.leaf_id}.ply", obj.vertices, obj.triangles)
    doc = {
        "format": FORMAT,
        "version": VERSION,
        "capture_id": capture_id,
        "station_id": cfg.station_id,
        "family": cfg.family,
        "plant_id": plant_id,
        "scene": sim.scene,
        "plants": getattr(sim, "plants", "fixed"),
        "seed": int(sim.seed),
        "units": {"length": "mm", "area": "cm2", "angle": "deg"},
        "wavelengths_nm": None if wl is None else [float(x) for x in wl],
        "plant": {
            "leaf_count": len(leaves),
            "area_cm2": float(sum(r["area_cm2"] for r in leaves)),
            "objects": sorted(o.name for o in scene.objects),
        },
        "leaves": leaves,
        "carrier": views,
        "station": station_record(cfg),
    }
    path = out / TRUTH_JSON
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    os.replace(tmp, path)
    return path


@dataclass(frozen=True)
class TrueLeaf:
    leaf_id: int
    area_cm2: float
    inclination_deg: float
    normal: np.ndarray
    centroid_platform_mm: np.ndarray
    centroid_station_mm: np.ndarray
    mesh_path: Path
    biochemistry: dict[str, float] | None
    reflectance: np.ndarray | None
    drawn: dict[str, float] | None

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """(vertices (n, 3) mm, triangles (m, 3)) of the leaf's true mesh, platform frame."""
        from plyfile import PlyData

        ply = PlyData.read(str(self.mesh_path))
        v = ply["vertex"]
        verts = np.column_stack([v["x"], v["y"], v["z"]]).astype(float)
        tris = np.vstack(ply["face"]["vertex_indices"]).astype(np.int64)
        return verts, tris


@dataclass(frozen=True)
class SimTruth:
    capture_id: str
    station_id: str
    family: str
    plant_id: str
    leaves: list[TrueLeaf]
    plant_area_cm2: float
    station: dict[str, Any]
    carrier: list[dict[str, Any]]
    wavelengths_nm: np.ndarray | None
    raw: dict[str, Any] = field(repr=False, default_factory=dict)


def read_truth(truth_dir: str | Path) -> SimTruth:
    """Read a folder written by :func:`write_truth` (``plantfuse sim truth``); a file of another
    format or version raises ``ValueError`` naming the file and field."""
    d = Path(truth_dir)
    path = d / TRUTH_JSON if d.is_dir() else d
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot read the truth file: {e}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ValueError(
            f"{path}: format {doc.get('format') if isinstance(doc, dict) else None!r} is not {FORMAT!r}"
        )
    if str(doc.get("version", "")).split(".")[0] != VERSION.split(".")[0]:
        raise ValueError(
            f"{path}: version {doc.get('version')!r}; this reader reads {VERSION.split('.')[0]}.x"
        )
    leaves = []
    for k, r in enumerate(doc.get("leaves", [])):
        try:
            leaves.append(
                TrueLeaf(
                    int(r["leaf_id"]),
                    float(r["area_cm2"]),
                    float(r["inclination_deg"]),
                    np.asarray(r["normal"], float),
                    np.asarray(r["centroid_platform_mm"], float),
                    np.asarray(r["centroid_station_mm"], float),
                    path.parent / r["mesh"],
                    r.get("biochemistry"),
                    None if r.get("reflectance") is None else np.asarray(r["reflectance"], float),
                    r.get("drawn"),
                )
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path}: leaves[{k}]: {type(e).__name__}: {e}") from None
    wl = doc.get("wavelengths_nm")
    return SimTruth(
        str(doc.get("capture_id", "")),
        str(doc["station_id"]),
        str(doc["family"]),
        str(doc["plant_id"]),
        leaves,
        float(doc["plant"]["area_cm2"]),
        doc["station"],
        list(doc.get("carrier", [])),
        None if wl is None else np.asarray(wl, float),
        doc,
    )
