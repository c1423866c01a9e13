"""The end-to-end benchmark's scorer: the only part of it that reads the simulation's truth.

It is handed what the station produced (the capture's MCAP, the products folder) and the station
file, builds its own simulated world for the plant id (the same generated plant the station
imaged: drivers/sim/plants.py is deterministic in the plant id) and compares:

* points: every fused point's distance to the nearest true surface (cloud-to-mesh, as
  CloudCompare's C2M; a shift along the surface is not seen), over the points whose nearest true
  surface is the plant;
* snapshot spectra: the leaf under a point is the one its RGB-D pixel's true ray hits, the point
  kept when the measured depth is within 3 mm of that hit's (not the nearest true surface within
  3 mm: the realistic station's cloud sits 3-4 mm off the truth, its mounting being tape-measured,
  and that gate kept only a fifth of the plant points);
* leaves: the traits product's leaves matched one-to-one to the true leaves by centroid (nearest
  first, within 40 mm); a true leaf with no match counts as 100 % area error. ``occluded`` leaves
  are those the depth sensor sees less than 99.5 % of (rays from its true pose, leaf alone vs
  the whole plant);
* spectra: a point's corrected reflectance against the true PROSPECT-D reflectance of the leaf
  under it; the flat-white reflectance of the same points (DN over the white board's DN at the
  same pixel, the board captured by the station like any scene);
* chlorophyll: the red-edge chlorophyll index CI = R(750-800) / R(695-740) - 1 (Gitelson et al.
  2003, Geophys. Res. Lett. 30(5)) of each leaf's median reflectance, against its true
  chlorophyll a+b: R^2 of the least-squares line.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.sim.leaf_optics import parse_name, reflectance
from drivers.sim.spectra import ptfe
from drivers.sim.world import SimWorld
from plantfuse_station.config import load_station

MATCH_MM = 40.0
VISIBLE_WHOLE = 0.995


def red_edge_ci(spectra: np.ndarray, wl_nm: np.ndarray) -> np.ndarray:
    """Gitelson's red-edge chlorophyll index of reflectance spectra (..., bands)."""
    wl = np.asarray(wl_nm, float)
    nir = (wl >= 750) & (wl <= 800)
    edge = (wl >= 695) & (wl <= 740)
    if not nir.any() or not edge.any():
        raise ValueError(f"bands {wl.min():.0f}-{wl.max():.0f} nm do not cover 695-800 nm")
    return (
        np.nanmean(spectra[..., nir], -1) / np.maximum(np.nanmean(spectra[..., edge], -1), 1e-6)
        - 1.0
    )


def r2_line(x: np.ndarray, y: np.ndarray) -> float:
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 3:
        return float("nan")
    return float(np.corrcoef(x[ok], y[ok])[0, 1] ** 2)


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """(points, spectra, scalars) of a product PLY, read with plyfile (not our reader)."""
    from plyfile import PlyData

    from processing.export import ply_band_properties, ply_scalar_properties

    v = PlyData.read(str(path))["vertex"].data
    names = v.dtype.names
    bands = ply_band_properties(names)
    pts = np.column_stack([v["x"], v["y"], v["z"]]).astype(float)
    spec = np.column_stack([v[b] for b in bands]).astype(float) if bands else np.zeros((len(v), 0))
    other = {name: np.asarray(v[prop]) for name, prop in ply_scalar_properties(names).items()}
    other.update(
        {n: np.asarray(v[n]) for n in ("nx", "ny", "nz", "red", "green", "blue") if n in names}
    )
    return pts, spec, other


@dataclass
class TruthScene:
    """The true plant in the station frame of one capture (pushbroom: the stage at the depth
    capture's position)."""

    world: SimWorld
    offset_mm: np.ndarray  # platform -> station translation
    objects: list = field(default_factory=list)
    rotation: np.ndarray | None = (
        None  # platform -> station rotation (snapshot holder), before offset
    )

    def to_station(self, v: np.ndarray) -> np.ndarray:
        return (v if self.rotation is None else v @ self.rotation.T) + self.offset_mm

    def __post_init__(self) -> None:
        import open3d as o3d

        self.objects = list(self.world.scene.objects)
        self._rc = o3d.t.geometry.RaycastingScene()
        for o in self.objects:
            self._rc.add_triangles(
                o3d.core.Tensor(self.to_station(o.vertices).astype(np.float32)),
                o3d.core.Tensor(o.triangles.astype(np.uint32)),
            )

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance to and index of the nearest true object, per point."""
        import open3d as o3d

        ans = self._rc.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
        near = ans["points"].numpy().astype(float)
        return np.linalg.norm(points - near, axis=1), ans["geometry_ids"].numpy().astype(int)

    def leaves(self) -> list[dict]:
        out = []
        for i, o in enumerate(self.objects):
            if o.leaf_id < 0:
                continue
            n = o.plane_normal()
            out.append(
                {
                    "object": i,
                    "leaf_id": o.leaf_id,
                    "area_cm2": o.area_mm2() / 100.0,
                    "inclination_deg": float(np.degrees(np.arccos(np.clip(n[2], -1, 1)))),
                    "centroid_mm": self.to_station(o.vertices).mean(0),
                    "chlorophyll": parse_name(o.material.spectrum).cab,
                    "spectrum": o.material.spectrum,
                }
            )
        return out

    def visible_fraction(self, depth_pose, intrinsics) -> dict[int, float]:
        """Per leaf id: depth-sensor rays that hit it in the whole scene / with the leaf alone."""
        from drivers.sim.render import Raycaster
        from drivers.sim.scene import Scene

        rays = intrinsics.pixel_rays().reshape(-1, 3)
        dirs = rays / np.linalg.norm(rays, axis=1, keepdims=True) @ depth_pose.rotation.T
        origin = depth_pose.translation - self.offset_mm
        seen = self.world.raycaster.leaf_id[
            np.clip(self.world.raycaster.cast(origin, dirs).obj, 0, None)
        ]
        seen = np.where(self.world.raycaster.cast(origin, dirs).hit, seen, -1)
        out = {}
        for o in self.objects:
            if o.leaf_id < 0:
                continue
            alone = Raycaster(Scene([o]))
            n_alone = int(alone.cast(origin, dirs).hit.sum())
            out[o.leaf_id] = float((seen == o.leaf_id).sum() / max(1, n_alone))
        return out


def truth_for(
    station_yaml: Path, plant_id: str, offset_mm: np.ndarray, rotation: np.ndarray | None = None
) -> TruthScene:
    world = SimWorld.from_config(load_station(station_yaml))
    world.present_plant(plant_id)
    return TruthScene(world, np.asarray(offset_mm, float), rotation=rotation)


def leaf_centroid(leaf: dict) -> np.ndarray:
    """A traits.json leaf's centroid (mm): the schema's ``centroid_{x,y,z}_mm`` fields."""
    if "centroid_mm" in leaf:
        return np.asarray(leaf["centroid_mm"], float)
    return np.array(
        [
            np.nan if leaf[f"centroid_{a}_mm"] is None else float(leaf[f"centroid_{a}_mm"])
            for a in "xyz"
        ]
    )


def match_leaves(truth: list[dict], found: list[dict]) -> list[tuple[dict, dict | None]]:
    """One-to-one, nearest centroids first, within :data:`MATCH_MM`."""
    pairs = []
    for t in truth:
        for j, f in enumerate(found):
            d = float(np.linalg.norm(leaf_centroid(f) - t["centroid_mm"]))
            pairs.append((d, t["leaf_id"], j))
    used_t, used_f, match = set(), set(), {}
    for d, ti, j in sorted(pairs):
        if d > MATCH_MM or ti in used_t or j in used_f:
            continue
        used_t.add(ti)
        used_f.add(j)
        match[ti] = found[j]
    return [(t, match.get(t["leaf_id"])) for t in truth]


@dataclass
class PlantScore:
    plant_id: str
    point_errors_mm: np.ndarray
    leaves: list[
        dict
    ]  # per true leaf: area/inclination truth and estimate, occluded, chlorophyll, CIs
    spectral_rel_errors: np.ndarray


def score_pushbroom(
    station_yaml: Path,
    plant_id: str,
    mcap: Path,
    products: Path,
    white_dn: np.ndarray,
    dark_dn: float,
) -> PlantScore:
    """Score one pushbroom capture's products. ``white_dn`` (pixels, bands): the station's own
    capture of a white PTFE board (its reflectance: :func:`drivers.sim.spectra.ptfe`)."""
    import json

    from calibration.model import PushbroomCalibration
    from plantfuse_station.recordings.replay import load_capture

    inputs = load_capture(mcap)
    p_d = float(inputs.depth_stage_position_mm)
    truth = truth_for(station_yaml, plant_id, np.array([0.0, -p_d, 0.0]))
    cfg = load_station(station_yaml)
    cal = PushbroomCalibration.from_dict(
        json.loads(Path(cfg.resolve(cfg.processing.calibration)).read_text())
    )

    pts, dn, _ = read_ply(products / "cloud.ply")
    refl_pts, refl, extra = read_ply(products / "reflectance_view00.ply")
    flags = extra.get("reflectance_flags", np.zeros(len(refl_pts), int))
    dist, obj = truth.closest(pts)
    plant = np.array([o.is_plant for o in truth.objects])[obj]
    point_errors = dist[plant]

    # corrected and flat-white reflectance of the unflagged points on leaves
    r_dist, r_obj = truth.closest(refl_pts)
    leaf_of = np.array([o.leaf_id for o in truth.objects])[r_obj]
    wl = np.asarray(inputs.wavelengths_nm, float)
    on_leaf = (leaf_of >= 0) & (r_dist < 3.0)
    good = on_leaf & (flags == 0) & np.all(np.isfinite(refl), 1)
    # flat white: project the points with the station's calibration to their pixel v
    depth_pts = (
        cal.depth_pose_station.inverse().apply(refl_pts)
        if cal.depth_pose_station is not None
        else refl_pts
    )
    _, v, _ = cal.project(depth_pts, p_d)
    v = np.clip(np.rint(np.nan_to_num(v)).astype(int), 0, white_dn.shape[0] - 1)
    dn_at = _dn_of_points(pts, dn, refl_pts)
    flat = (dn_at - dark_dn) / np.maximum(white_dn[v] - dark_dn, 1e-6) * ptfe(wl)

    true_spec = {}
    for t in truth.leaves():
        true_spec[t["leaf_id"]] = reflectance(parse_name(t["spectrum"]), wl)
    ref = np.stack([true_spec.get(int(k), np.full(len(wl), np.nan)) for k in leaf_of])
    rel = np.sqrt(np.nanmean(((refl - ref) / ref) ** 2, axis=1))[good]

    found = json.loads((products / "traits.json").read_text())["leaves"]
    visible = truth.visible_fraction(
        truth.world.truth.depth_pose, truth.world.truth.depth_intrinsics
    )
    leaves = []
    for t, f in match_leaves(truth.leaves(), found):
        sel = good & (leaf_of == t["leaf_id"])
        leaves.append(
            {
                "leaf_id": t["leaf_id"],
                "area_true_cm2": t["area_cm2"],
                "inclination_true_deg": t["inclination_deg"],
                "area_cm2": None if f is None or f["area_cm2"] is None else float(f["area_cm2"]),
                "inclination_deg": None
                if f is None or f["inclination_deg"] is None
                else float(f["inclination_deg"]),
                "visible_fraction": visible.get(t["leaf_id"], 0.0),
                "chlorophyll": t["chlorophyll"],
                "points": int(sel.sum()),
                "ci_corrected": float(red_edge_ci(np.median(refl[sel], 0), wl))
                if sel.sum() >= 20
                else float("nan"),
                "ci_flat_white": float(red_edge_ci(np.median(flat[sel], 0), wl))
                if sel.sum() >= 20
                else float("nan"),
                "ci_true": float(red_edge_ci(true_spec[t["leaf_id"]], wl)),
                "rmse_corrected": float(np.mean(np.sqrt(np.mean((refl[sel] - ref[sel]) ** 2, 1))))
                if sel.any()
                else float("nan"),
                "rmse_flat_white": float(np.mean(np.sqrt(np.mean((flat[sel] - ref[sel]) ** 2, 1))))
                if sel.any()
                else float("nan"),
            }
        )
    return PlantScore(plant_id, point_errors, leaves, rel)


def _dn_of_points(pts: np.ndarray, dn: np.ndarray, query: np.ndarray) -> np.ndarray:
    """The DN spectra of the fused cloud at the corrected cloud's points (the same points, the
    correction keeps the fused geometry; matched by nearest neighbour to be safe)."""
    if len(pts) == len(query) and np.allclose(pts, query, atol=1e-3):
        return dn
    from scipy.spatial import cKDTree

    _, idx = cKDTree(pts).query(query)
    return dn[idx]


def pushbroom_figures(scores: list[PlantScore]) -> dict[str, float]:
    errs = np.concatenate([s.point_errors_mm for s in scores])
    leaves = [leaf for s in scores for leaf in s.leaves]

    def area_err(leaf: dict) -> float:
        if leaf["area_cm2"] is None:
            return 100.0
        return 100.0 * abs(leaf["area_cm2"] - leaf["area_true_cm2"]) / leaf["area_true_cm2"]

    occluded = [leaf for leaf in leaves if leaf["visible_fraction"] < VISIBLE_WHOLE]
    matched = [leaf for leaf in leaves if leaf["inclination_deg"] is not None]
    chl = np.array([leaf["chlorophyll"] for leaf in leaves])
    ci = np.array([leaf["ci_corrected"] for leaf in leaves])
    ci_flat = np.array([leaf["ci_flat_white"] for leaf in leaves])
    rm_c = np.array([leaf["rmse_corrected"] for leaf in leaves])
    rm_f = np.array([leaf["rmse_flat_white"] for leaf in leaves])
    ok = np.isfinite(rm_c) & np.isfinite(rm_f)
    return {
        "plants": float(len(scores)),
        "point_error_mean_mm": float(errs.mean()),
        "point_error_p95_mm": float(np.percentile(errs, 95)),
        "point_error_max_mm": float(errs.max()),
        "points_scored": float(len(errs)),
        "leaves_true": float(len(leaves)),
        "leaves_matched": float(len(matched)),
        "leaves_occluded": float(len(occluded)),
        "leaf_area_error_pct": float(np.mean([area_err(leaf) for leaf in leaves])),
        "leaf_area_error_pct_visible": float(
            np.mean(
                [area_err(leaf) for leaf in leaves if leaf["visible_fraction"] >= VISIBLE_WHOLE]
                or [np.nan]
            )
        ),
        "leaf_area_error_pct_occluded": float(
            np.mean([area_err(leaf) for leaf in occluded] or [np.nan])
        ),
        "leaf_inclination_error_deg": float(
            np.mean(
                [abs(leaf["inclination_deg"] - leaf["inclination_true_deg"]) for leaf in matched]
                or [np.nan]
            )
        ),
        "spectral_rel_error_median": float(
            np.median(np.concatenate([s.spectral_rel_errors for s in scores]))
        ),
        "reflectance_rmse_corrected": float(np.mean(rm_c[ok])) if ok.any() else float("nan"),
        "reflectance_rmse_flat_white": float(np.mean(rm_f[ok])) if ok.any() else float("nan"),
        "reflectance_rmse_reduction_pct": float(100 * (1 - np.mean(rm_c[ok]) / np.mean(rm_f[ok])))
        if ok.any()
        else float("nan"),
        "chlorophyll_index_r2": r2_line(ci, chl),
        "chlorophyll_index_r2_flat_white": r2_line(ci_flat, chl),
        "chlorophyll_index_r2_true_spectra": r2_line(
            np.array([leaf["ci_true"] for leaf in leaves]), chl
        ),
        "leaves_with_ci": float(np.isfinite(ci).sum()),
    }


# ------------------------------------------------------------------------------ snapshot
@dataclass
class SnapshotScore:
    plant_id: str
    ssim: float
    rmse: dict[
        str, list[float]
    ]  # per point RMSE: corrected / flat_white, unflagged and all plant points
    flagged: tuple[int, int]  # flagged plant points, plant points
    leaves: list[dict]
    multiview: dict[str, float]
    end_point_errors_px: list[float]  # when the capture registered through the stored camera model


def _holder(world: SimWorld, angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Platform -> station (rotation, offset) with the holder at ``angle_deg`` (the sim's own
    carrier model, :meth:`SimWorld.carrier_pose`)."""
    a = np.radians(angle_deg)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    axis = world.rotation_axis_mm
    return rz, axis - rz @ axis


def score_snapshot(
    station_yaml: Path,
    plant_id: str,
    mcap: Path,
    products: Path,
    metrics: dict,
    white_dn: np.ndarray,
    dark_dn: float,
) -> SnapshotScore:
    """Score one snapshot capture's products: each view's corrected reflectance
    (``reflectance_viewNN.ply``) and its flat-white reflectance (the registered DN of
    ``cloud_viewNN.ply`` over the white board's DN at the snapshot pixel the station's stored
    camera model maps the point to) against the true reflectance of the leaf under each point."""
    import json

    from plantfuse_station.geometry import geometry_path, load_geometry
    from plantfuse_station.recordings.replay import load_capture
    from processing.cloud import SpectralCloud
    from processing.multiview import merge_views
    from processing.registration.camera_model import KEY, CameraModel

    from plantfuse_station.stages.registration import undistort_views
    from plantfuse_station.stages.stage_files import area_intrinsics

    cfg = load_station(station_yaml)
    inputs = load_capture(mcap)
    # the products' (row, col) index the stage's pinhole views (undistort_views); the snapshot
    # pixel a point maps to is in the pinhole snapshot image when the stage undistorted the cube
    # with the calibrated lens (the white board's DN and the truth are in the raw image)
    calibrated_lenses = area_intrinsics(cfg)
    snapshot_lens = calibrated_lenses.get("snapshot")
    pinhole_views, undistorted = undistort_views(inputs.views, calibrated_lenses)
    wl = np.asarray(inputs.views[0].spectral.wavelengths_nm, float)
    calib = json.loads(Path(cfg.resolve(cfg.processing.calibration)).read_text())
    model = CameraModel.from_dict(calib[KEY])
    import cv2

    world = SimWorld.from_config(cfg)
    world.present_plant(plant_id)
    true_spec = {
        o.leaf_id: reflectance(parse_name(o.material.spectrum), wl) for o in world.scene.leaves()
    }
    chl = {o.leaf_id: parse_name(o.material.spectrum).cab for o in world.scene.leaves()}
    rmse = {"corrected": [], "flat_white": [], "corrected_all": [], "flat_white_all": []}
    per_leaf: dict[int, dict[str, list]] = {
        k: {"corrected": [], "flat_white": []} for k in true_spec
    }
    flagged = [0, 0]
    mv_clouds = {"corrected": [], "flat_white": []}
    angles, uses = [], []
    epe: list[float] = []
    for k, view in enumerate(inputs.views):
        refl_path, dn_path = (
            products / f"reflectance_view{k:02d}.ply",
            products / f"cloud_view{k:02d}.ply",
        )
        if not refl_path.exists() or not dn_path.exists():
            continue
        rot, off = _holder(world, view.angle_deg)
        pin = pinhole_views[k].rgbd
        pts, refl, extra = read_ply(refl_path)
        dpts, dn, dextra = read_ply(dn_path)
        dn = _dn_of_points(dpts, dn, pts)
        rows = np.asarray(dextra["row"]).astype(int)
        cols = np.asarray(dextra["col"]).astype(int)
        if len(dpts) != len(pts):
            from scipy.spatial import cKDTree

            _, idx = cKDTree(dpts).query(pts)
            rows, cols = rows[idx], cols[idx]
        # the flat white at the snapshot pixel each point maps to (the stored camera model)
        depth = pin.depth_mm[rows, cols]
        ray = np.column_stack(
            [
                (cols - model.rgbd_intrinsics.cx) / model.rgbd_intrinsics.fx,
                (rows - model.rgbd_intrinsics.cy) / model.rgbd_intrinsics.fy,
                np.ones(len(rows)),
            ]
        )
        x_rgbd = ray * depth[:, None]
        kmat = np.array(
            [
                [model.snapshot_intrinsics.fx, 0, model.snapshot_intrinsics.cx],
                [0, model.snapshot_intrinsics.fy, model.snapshot_intrinsics.cy],
                [0, 0, 1.0],
            ]
        )
        uv, _ = cv2.projectPoints(x_rgbd.reshape(-1, 1, 3), model.rvec, model.tvec_mm, kmat, None)
        uv = uv.reshape(-1, 2)
        if (
            snapshot_lens is not None and snapshot_lens.has_distortion
        ):  # pinhole -> raw snapshot pixels
            k_s = model.snapshot_intrinsics
            uv = snapshot_lens.project(
                np.column_stack(
                    [(uv[:, 0] - k_s.cx) / k_s.fx, (uv[:, 1] - k_s.cy) / k_s.fy, np.ones(len(uv))]
                )
            )
        h, w = white_dn.shape[:2]
        px = np.clip(np.rint(np.nan_to_num(uv[:, 0])).astype(int), 0, w - 1)
        py = np.clip(np.rint(np.nan_to_num(uv[:, 1])).astype(int), 0, h - 1)
        flat = (dn - dark_dn) / np.maximum(white_dn[py, px] - dark_dn, 1e-6) * ptfe(wl)

        # the leaf under each point: what its RGB-D pixel's true ray hits (not the nearest true
        # surface: the station places the cloud with its tape-measured mounting, a few mm off the
        # truth, and a 3-D gate would score only the points that error happens to spare)
        pinhole_depth = "depth" in undistorted
        leaf_of, z_true = _pixel_truth(world, rot, off, rows, cols, pinhole_depth)
        plant = (leaf_of >= 0) & (np.abs(depth - z_true) < 3.0) & np.all(np.isfinite(refl), 1)
        epe += _end_point_errors(
            world, rot, off, rows[plant], cols[plant], uv[plant], pinhole_depth
        )
        flags = np.asarray(extra.get("reflectance_flags", np.zeros(len(pts), int)))
        good = plant & (flags == 0)
        flagged[0] += int((plant & (flags != 0)).sum())
        flagged[1] += int(plant.sum())
        ref = np.stack([true_spec.get(int(i), np.full(len(wl), np.nan)) for i in leaf_of])
        for name, x in (("corrected", refl), ("flat_white", flat)):
            e = np.sqrt(np.mean((x - ref) ** 2, axis=1))
            rmse[name] += e[good].tolist()
            rmse[name + "_all"] += e[plant].tolist()
            for lid in per_leaf:
                sel = good & (leaf_of == lid)
                if sel.any():
                    per_leaf[lid][name].append(x[sel])
        for name, x in (("corrected", refl), ("flat_white", flat)):
            mv_clouds[name].append(
                SpectralCloud(pts, x.astype(np.float32), wl, quantity="reflectance", view_id=k)
            )
        angles.append(view.angle_deg)
        uses.append(good)
    geo = load_geometry(geometry_path(cfg), cfg.station_id)
    axis = np.asarray(geo.holder_axis.position_mm, float)
    direction = np.asarray(geo.holder_axis.direction, float)
    mv = {}
    if len(angles) >= 2:
        for name in mv_clouds:
            res = merge_views(mv_clouds[name], angles, axis, direction, voxel_mm=3.0, use=uses)
            mv[name] = float(res.spread["mean_distance"])
    leaves = []
    for lid, d in per_leaf.items():
        row = {
            "leaf_id": lid,
            "chlorophyll": chl[lid],
            "ci_true": float(red_edge_ci(true_spec[lid], wl)),
        }
        for name in ("corrected", "flat_white"):
            pts_l = np.concatenate(d[name]) if d[name] else np.zeros((0, len(wl)))
            row[f"ci_{name}"] = (
                float(red_edge_ci(np.median(pts_l, 0), wl)) if len(pts_l) >= 20 else float("nan")
            )
            row["points"] = len(pts_l)
        leaves.append(row)
    reg = metrics.get("registration", {})
    used = bool(reg.get("camera_model", {}).get("used"))
    return SnapshotScore(
        plant_id,
        float(reg.get("ssim_mean", float("nan"))),
        rmse,
        tuple(flagged),
        leaves,
        mv,
        epe if used else [],
    )


def _true_rays(world: SimWorld, rows: np.ndarray, cols: np.ndarray, pinhole: bool) -> np.ndarray:
    """The true rays of RGB-D pixels (row, col) of the raw image, or (``pinhole``) of the image the
    stage undistorted with the lens the sensor reports (which is the true lens: the sim's sensor
    reports its factory calibration)."""
    intr = world.truth.depth_intrinsics
    return (intr.undistorted() if pinhole else intr).pixel_rays()[rows, cols]


def _pixel_truth(
    world: SimWorld,
    rot: np.ndarray,
    off: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    pinhole: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Per RGB-D pixel, the leaf id (-1: no leaf) its true ray hits with the holder at (rot,
    off), and the true depth (mm along the sensor's axis) of that hit."""
    t = world.truth
    rays = _true_rays(world, rows, cols, pinhole)
    dirs = (
        rays / np.linalg.norm(rays, axis=1, keepdims=True) @ t.depth_pose.rotation.T
    )  # station frame
    origin_pf = rot.T @ (t.depth_pose.translation - off)
    hits = world.raycaster.cast(origin_pf, dirs @ rot)
    leaf = np.where(hits.hit, world.raycaster.leaf_id[np.clip(hits.obj, 0, None)], -1)
    z = t.depth_pose.inverse().apply(hits.point @ rot.T + off)[:, 2]
    return leaf, np.where(hits.hit, z, np.nan)


def _end_point_errors(
    world: SimWorld,
    rot: np.ndarray,
    off: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    uv_est: np.ndarray,
    pinhole: bool = False,
) -> list[float]:
    """Distance (px, raw snapshot image) between where the stored camera model put each RGB-D
    pixel in the snapshot image and where the true surface seen by that pixel is in the true
    snapshot camera."""
    t = world.truth
    if t.snapshot_pose is None or not len(rows):
        return []
    rays = _true_rays(world, rows, cols, pinhole)
    dirs = (
        rays / np.linalg.norm(rays, axis=1, keepdims=True) @ t.depth_pose.rotation.T
    )  # station frame
    origin_pf = rot.T @ (t.depth_pose.translation - off)
    hits = world.raycaster.cast(
        origin_pf, dirs @ rot
    )  # platform frame (row vectors: d @ rot = rot.T d)
    p_station = hits.point @ rot.T + off
    p_cam = t.snapshot_pose.inverse().apply(p_station)
    uv_true = t.snapshot_intrinsics.project(p_cam)
    e = np.linalg.norm(uv_true - uv_est, axis=1)
    return e[hits.hit & np.isfinite(e)].tolist()


def snapshot_figures(scores: list[SnapshotScore]) -> dict[str, float]:
    def mean(name: str) -> float:
        v = [x for s in scores for x in s.rmse[name]]
        return float(np.mean(v)) if v else float("nan")

    leaves = [leaf for s in scores for leaf in s.leaves]
    chl = np.array([leaf["chlorophyll"] for leaf in leaves])
    mv_c = [s.multiview["corrected"] for s in scores if "corrected" in s.multiview]
    mv_f = [s.multiview["flat_white"] for s in scores if "flat_white" in s.multiview]
    flagged = sum(s.flagged[0] for s in scores)
    plant = sum(s.flagged[1] for s in scores)
    return {
        "plants": float(len(scores)),
        "registration_ssim": float(np.mean([s.ssim for s in scores])),
        "registration_end_point_error_px": float(
            np.mean([e for s in scores for e in s.end_point_errors_px])
        )
        if any(s.end_point_errors_px for s in scores)
        else float("nan"),
        "reflectance_rmse_corrected": mean("corrected"),
        "reflectance_rmse_flat_white": mean("flat_white"),
        "reflectance_rmse_reduction_pct": 100 * (1 - mean("corrected") / mean("flat_white")),
        "reflectance_rmse_reduction_all_pct": 100
        * (1 - mean("corrected_all") / mean("flat_white_all")),
        "flagged_pct": 100.0 * flagged / max(1, plant),
        "plant_points_scored": float(plant),
        "multiview_distance_corrected": float(np.mean(mv_c)) if mv_c else float("nan"),
        "multiview_distance_flat_white": float(np.mean(mv_f)) if mv_f else float("nan"),
        "multiview_distance_reduction_pct": float(100 * (1 - np.mean(mv_c) / np.mean(mv_f)))
        if mv_c
        else float("nan"),
        "leaves_true": float(len(leaves)),
        "chlorophyll_index_r2": r2_line(np.array([leaf["ci_corrected"] for leaf in leaves]), chl),
        "chlorophyll_index_r2_flat_white": r2_line(
            np.array([leaf["ci_flat_white"] for leaf in leaves]), chl
        ),
        "chlorophyll_index_r2_true_spectra": r2_line(
            np.array([leaf["ci_true"] for leaf in leaves]), chl
        ),
    }
