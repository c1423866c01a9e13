"""The end-to-end benchmark's scorer: the only part of it that reads the simulation's truth.

It is handed what the station produced (the capture's MCAP, the products folder) and the station
file, builds its own simulated world for the plant id (the same generated plant the station
imaged: drivers/sim/plants.py is deterministic in the plant id) and compares:

* points: every fused point's distance to the nearest true surface (cloud-to-mesh, as
  CloudCompare's C2M; a shift along the surface is not seen), over the points whose nearest true
  surface is the plant;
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
    return np.nanmean(spectra[..., nir], -1) / np.maximum(np.nanmean(spectra[..., edge], -1), 1e-6) - 1.0


def r2_line(x: np.ndarray, y: np.ndarray) -> float:
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 3:
        return float("nan")
    return float(np.corrcoef(x[ok], y[ok])[0, 1] ** 2)


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """(points, spectra, scalars) of a product PLY, read with plyfile (not our reader)."""
    from plyfile import PlyData

    v = PlyData.read(str(path))["vertex"].data
    names = v.dtype.names
    bands = sorted(n for n in names if n.startswith("band_"))
    pts = np.column_stack([v["x"], v["y"], v["z"]]).astype(float)
    spec = np.column_stack([v[b] for b in bands]).astype(float) if bands else np.zeros((len(v), 0))
    other = {n: np.asarray(v[n]) for n in names if not n.startswith("band_") and n not in ("x", "y", "z")}
    return pts, spec, other


@dataclass
class TruthScene:
    """The true plant in the station frame of one capture (pushbroom: the stage at the depth
    capture's position)."""

    world: SimWorld
    offset_mm: np.ndarray  # platform -> station translation
    objects: list = field(default_factory=list)

    def __post_init__(self) -> None:
        import open3d as o3d

        self.objects = list(self.world.scene.objects)
        self._rc = o3d.t.geometry.RaycastingScene()
        for o in self.objects:
            self._rc.add_triangles(o3d.core.Tensor((o.vertices + self.offset_mm).astype(np.float32)),
                                   o3d.core.Tensor(o.triangles.astype(np.uint32)))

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
            out.append({"object": i, "leaf_id": o.leaf_id, "area_cm2": o.area_mm2() / 100.0,
                        "inclination_deg": float(np.degrees(np.arccos(np.clip(n[2], -1, 1)))),
                        "centroid_mm": o.vertices.mean(0) + self.offset_mm,
                        "chlorophyll": parse_name(o.material.spectrum).cab, "spectrum": o.material.spectrum})
        return out

    def visible_fraction(self, depth_pose, intrinsics) -> dict[int, float]:
        """Per leaf id: depth-sensor rays that hit it in the whole scene / with the leaf alone."""
        from drivers.sim.render import Raycaster
        from drivers.sim.scene import Scene

        rays = intrinsics.pixel_rays().reshape(-1, 3)
        dirs = rays / np.linalg.norm(rays, axis=1, keepdims=True) @ depth_pose.rotation.T
        origin = depth_pose.translation - self.offset_mm
        seen = self.world.raycaster.leaf_id[np.clip(self.world.raycaster.cast(origin, dirs).obj, 0, None)]
        seen = np.where(self.world.raycaster.cast(origin, dirs).hit, seen, -1)
        out = {}
        for o in self.objects:
            if o.leaf_id < 0:
                continue
            alone = Raycaster(Scene([o]))
            n_alone = int(alone.cast(origin, dirs).hit.sum())
            out[o.leaf_id] = float((seen == o.leaf_id).sum() / max(1, n_alone))
        return out


def truth_for(station_yaml: Path, plant_id: str, offset_mm: np.ndarray) -> TruthScene:
    world = SimWorld.from_config(load_station(station_yaml))
    world.present_plant(plant_id)
    return TruthScene(world, np.asarray(offset_mm, float))


def match_leaves(truth: list[dict], found: list[dict]) -> list[tuple[dict, dict | None]]:
    """One-to-one, nearest centroids first, within :data:`MATCH_MM`."""
    pairs = []
    for t in truth:
        for j, f in enumerate(found):
            d = float(np.linalg.norm(np.asarray(f["centroid_mm"], float) - t["centroid_mm"]))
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
    leaves: list[dict]  # per true leaf: area/inclination truth and estimate, occluded, chlorophyll, CIs
    spectral_rel_errors: np.ndarray


def score_pushbroom(station_yaml: Path, plant_id: str, mcap: Path, products: Path,
                    white_dn: np.ndarray, dark_dn: float) -> PlantScore:
    """Score one pushbroom capture's products. ``white_dn`` (pixels, bands): the station's own
    capture of a white PTFE board (its reflectance: :func:`drivers.sim.spectra.ptfe`)."""
    import json

    from calibration.model import PushbroomCalibration
    from plantfuse_station.replay import load_capture

    inputs = load_capture(mcap)
    p_d = float(inputs.depth_stage_position_mm)
    truth = truth_for(station_yaml, plant_id, np.array([0.0, -p_d, 0.0]))
    cfg = load_station(station_yaml)
    cal = PushbroomCalibration.from_dict(json.loads(Path(cfg.resolve(cfg.processing.calibration)).read_text()))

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
    depth_pts = cal.depth_pose_station.inverse().apply(refl_pts) if cal.depth_pose_station is not None else refl_pts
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
    visible = truth.visible_fraction(truth.world.truth.depth_pose, truth.world.truth.depth_intrinsics)
    leaves = []
    for t, f in match_leaves(truth.leaves(), found):
        sel = good & (leaf_of == t["leaf_id"])
        leaves.append({
            "leaf_id": t["leaf_id"], "area_true_cm2": t["area_cm2"], "inclination_true_deg": t["inclination_deg"],
            "area_cm2": None if f is None else float(f["area_cm2"]),
            "inclination_deg": None if f is None else float(f["inclination_deg"]),
            "visible_fraction": visible.get(t["leaf_id"], 0.0), "chlorophyll": t["chlorophyll"],
            "points": int(sel.sum()),
            "ci_corrected": float(red_edge_ci(np.median(refl[sel], 0), wl)) if sel.sum() >= 20 else float("nan"),
            "ci_flat_white": float(red_edge_ci(np.median(flat[sel], 0), wl)) if sel.sum() >= 20 else float("nan"),
            "ci_true": float(red_edge_ci(true_spec[t["leaf_id"]], wl)),
            "rmse_corrected": float(np.mean(np.sqrt(np.mean((refl[sel] - ref[sel]) ** 2, 1)))) if sel.any() else float("nan"),
            "rmse_flat_white": float(np.mean(np.sqrt(np.mean((flat[sel] - ref[sel]) ** 2, 1)))) if sel.any() else float("nan"),
        })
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
        "point_error_mean_mm": float(errs.mean()), "point_error_p95_mm": float(np.percentile(errs, 95)),
        "point_error_max_mm": float(errs.max()), "points_scored": float(len(errs)),
        "leaves_true": float(len(leaves)), "leaves_matched": float(len(matched)),
        "leaves_occluded": float(len(occluded)),
        "leaf_area_error_pct": float(np.mean([area_err(leaf) for leaf in leaves])),
        "leaf_area_error_pct_visible": float(np.mean([area_err(leaf) for leaf in leaves
                                                      if leaf["visible_fraction"] >= VISIBLE_WHOLE] or [np.nan])),
        "leaf_area_error_pct_occluded": float(np.mean([area_err(leaf) for leaf in occluded] or [np.nan])),
        "leaf_inclination_error_deg": float(np.mean([abs(leaf["inclination_deg"] - leaf["inclination_true_deg"])
                                                     for leaf in matched] or [np.nan])),
        "spectral_rel_error_median": float(np.median(np.concatenate([s.spectral_rel_errors for s in scores]))),
        "reflectance_rmse_corrected": float(np.mean(rm_c[ok])) if ok.any() else float("nan"),
        "reflectance_rmse_flat_white": float(np.mean(rm_f[ok])) if ok.any() else float("nan"),
        "reflectance_rmse_reduction_pct": float(100 * (1 - np.mean(rm_c[ok]) / np.mean(rm_f[ok]))) if ok.any() else float("nan"),
        "chlorophyll_index_r2": r2_line(ci, chl),
        "chlorophyll_index_r2_flat_white": r2_line(ci_flat, chl),
        "chlorophyll_index_r2_true_spectra": r2_line(np.array([leaf["ci_true"] for leaf in leaves]), chl),
        "leaves_with_ci": float(np.isfinite(ci).sum()),
    }
