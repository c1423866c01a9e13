"""Traits of a several-head station (issue 25, item 4): each leaf measured on the union of its
heads' surfaces (processing/heads_traits.py), so the part of a leaf hidden from the top head is
measured from the side head, the surface both saw is counted once, and every leaf says which
heads saw it; then the traits stage on a small simulated two-head capture."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drivers.geometry import PinholeIntrinsics, Pose
from processing.cloud import SpectralCloud
from processing.heads_traits import (
    HeadLeaves,
    covering_labels,
    identify_head_leaves,
    leaves_over_heads,
    union_leaf_areas,
)
from processing.segmentation import label_leaves, plant_mask
from processing.traits import leaf_traits

WL = np.array([550.0, 670.0, 800.0])
LEAF_SPECTRUM = np.array([0.10, 0.05, 0.50])
SOIL_SPECTRUM = np.array([0.20, 0.22, 0.26])


class Ellipse:
    """A level elliptical leaf: centre (x, y, z) mm, semi-axes along X and Y."""

    def __init__(self, centre, a: float, b: float) -> None:
        self.c = np.asarray(centre, float)
        self.a, self.b = a, b

    def area_mm2(self) -> float:
        return float(np.pi * self.a * self.b)

    def hit(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Ray parameter t of each ray (o + t d) through the leaf, inf where it misses."""
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.c[2] - o[2]) / d[:, 2]
        p = o + t[:, None] * d
        inside = ((p[:, 0] - self.c[0]) / self.a) ** 2 + ((p[:, 1] - self.c[1]) / self.b) ** 2
        return np.where((t > 0) & (inside <= 1.0), t, np.inf)

    def samples(self, step: float = 0.25) -> np.ndarray:
        """Points on the leaf on a ``step`` mm lattice (each stands for step^2 of it)."""
        g = np.arange(-1.0, 1.0, step / max(self.a, self.b)) + 0.5 * step / max(self.a, self.b)
        x, y = np.meshgrid(g * max(self.a, self.b), g * max(self.a, self.b))
        x, y = x.ravel(), y.ravel()
        on = (x / self.a) ** 2 + (y / self.b) ** 2 <= 1.0
        return np.column_stack([x[on], y[on], np.zeros(on.sum())]) + self.c


def look_at(position, target) -> Pose:
    """A camera at ``position`` whose optical axis points at ``target`` (its x axis level)."""
    z = np.asarray(target, float) - np.asarray(position, float)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z) if abs(z[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return Pose(np.column_stack([x, y, z]), np.asarray(position, float))


INTR = PinholeIntrinsics(320, 240, 500.0, 500.0, 159.5, 119.5)
TOP = look_at([150.0, 0.0, 800.0], [150.0, 0.0, 110.0])
SIDE = look_at(
    [150.0 + 700 * np.sin(np.pi / 4), 0.0, 110.0 + 700 * np.cos(np.pi / 4)], [150, 0, 110]
)


def render(pose: Pose, leaves: list[Ellipse]) -> tuple[SpectralCloud, np.ndarray]:
    """The organised station-frame cloud a depth sensor at ``pose`` sees of the leaves over a
    level soil at z = 0 (leaf spectra green, soil grey), and which leaf each point is (-1 soil)."""
    rays = INTR.pixel_rays().reshape(-1, 3)
    d = rays @ pose.rotation.T
    o = pose.translation
    t_soil = np.where(d[:, 2] < 0, -o[2] / d[:, 2], np.inf)
    hits = np.stack([leaf.hit(o, d) for leaf in leaves] + [t_soil])
    which = np.argmin(hits, axis=0)
    t = hits[which, np.arange(len(d))]
    ok = np.isfinite(t)
    rows, cols = np.divmod(np.arange(len(d)), INTR.width)
    obj = np.where(which[ok] == len(leaves), -1, which[ok])
    spectra = np.where(obj[:, None] >= 0, LEAF_SPECTRUM, SOIL_SPECTRUM).astype(np.float32)
    cloud = SpectralCloud(
        points_mm=o + t[ok, None] * d[ok],
        spectra=spectra,
        wavelengths_nm=WL,
        grid_index=np.column_stack([rows[ok], cols[ok]]),
        grid_shape=(INTR.height, INTR.width),
        quantity="reflectance",
        frame="station",
        depth_pose_station=pose,
        depth_intrinsics=INTR,
    )
    return cloud, obj


def seen_from(pose: Pose, leaves: list[Ellipse], k: int, pts: np.ndarray) -> np.ndarray:
    """Which points of leaf ``k`` a camera at ``pose`` sees (no other leaf on the way)."""
    d = pose.translation - pts
    blocked = np.zeros(len(pts), bool)
    for j, leaf in enumerate(leaves):
        if j == k:
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (leaf.c[2] - pts[:, 2]) / d[:, 2]  # 0 < t < 1: between the point and the camera
        q = pts + t[:, None] * d
        inside = ((q[:, 0] - leaf.c[0]) / leaf.a) ** 2 + ((q[:, 1] - leaf.c[1]) / leaf.b) ** 2
        blocked |= (t > 0) & (t < 1) & (inside <= 1.0)
    return ~blocked


def head(name: str, pose: Pose, leaves: list[Ellipse], stage_mm: float = 0.0) -> HeadLeaves:
    cloud, _ = render(pose, leaves)
    plant = plant_mask(cloud)
    labels = label_leaves(cloud, plant)
    cloud.attributes["plant"] = plant
    return HeadLeaves(name, cloud, labels, stage_mm)


# a leaf at 100 mm, its west part under a second leaf at 130 mm: hidden from the top head,
# seen by the side head (east, 45 deg) under the upper leaf's east edge
LOWER = Ellipse([150.0, 0.0, 100.0], 45.0, 30.0)
UPPER = Ellipse([100.0, 0.0, 130.0], 32.0, 40.0)


@pytest.fixture(scope="module")
def scene():
    leaves = [LOWER, UPPER]
    top = head("top", TOP, leaves)
    side = head("side", SIDE, leaves)
    plant = leaves_over_heads([top, side], plant_masks=[top.cloud.attributes["plant"], None])
    return leaves, top, side, plant


def _leaf_at(plant, centre) -> object:
    """The plant's leaf whose centroid is nearest ``centre``."""
    return min(
        plant.leaves,
        key=lambda m: np.linalg.norm(np.asarray(m.traits.centroid_mm)[:2] - np.asarray(centre)[:2]),
    )


def test_a_leaf_partly_hidden_from_the_top_is_measured_from_the_side(scene) -> None:
    leaves, top, side, plant = scene
    pts = LOWER.samples(0.5)
    by_top = seen_from(TOP, leaves, 0, pts)
    by_side = seen_from(SIDE, leaves, 0, pts)
    true = LOWER.area_mm2() / 100.0
    seen_top = by_top.mean() * true
    seen_any = (by_top | by_side).mean() * true
    assert seen_top < 0.8 * true and seen_any > seen_top + 0.1 * true  # the scene does its job
    # the top head alone (the one-head traits stage) measures what it sees
    one = leaf_traits(top.cloud, top.labels, plant=top.cloud.attributes["plant"])
    one_lower = min(one, key=lambda t: np.linalg.norm(np.asarray(t.centroid_mm)[:2] - [150, 0]))
    assert one_lower.area_measured_cm2 == pytest.approx(seen_top, rel=0.04)
    # both heads: the union of what each saw, each patch once
    lower = _leaf_at(plant, LOWER.c)
    assert lower.heads == ["top", "side"]
    assert lower.traits.area_measured_cm2 == pytest.approx(seen_any, rel=0.03)
    assert lower.added_by_head_cm2["side"] == pytest.approx(seen_any - seen_top, rel=0.2)
    assert lower.traits.visible_fraction == pytest.approx(
        lower.traits.area_measured_cm2 / lower.traits.area_cm2
    )
    assert abs(lower.traits.area_measured_cm2 - seen_any) < abs(
        one_lower.area_measured_cm2 - seen_any
    )


def test_surface_both_heads_saw_is_counted_once(scene) -> None:
    leaves, top, side, plant = scene
    upper = _leaf_at(plant, UPPER.c)  # nothing hides it from either head
    true = UPPER.area_mm2() / 100.0
    assert set(upper.heads) == {"top", "side"}
    alone = {n: upper.measured_by_head_cm2[n] for n in upper.heads}
    assert alone["side"] > 0.5 * true  # the side saw most of it too ...
    assert upper.traits.area_measured_cm2 == pytest.approx(true, rel=0.03)  # ... counted once
    assert upper.added_by_head_cm2["side"] < 0.02 * true
    assert upper.shared_cm2 == pytest.approx(alone["side"], rel=0.05)
    # the plant: its leaves, not the sum over heads
    total = sum(m.traits.area_measured_cm2 for m in plant.leaves)
    by_heads = sum(sum(m.measured_by_head_cm2.values()) for m in plant.leaves)
    assert total < by_heads - 0.4 * true
    assert len(plant.leaves) == 2


def test_per_point_provenance(scene) -> None:
    leaves, top, side, plant = scene
    # the side's points counted are the lower leaf's part hidden from the top (but for the
    # pixels along the upper leaf's outline, where the two lattices' footprints meet)
    counted = plant.counted["side"] & (plant.labels["side"] >= 0)
    assert counted.any()
    pts = side.cloud.points_mm[counted]
    assert seen_from(TOP, leaves, 0, pts).mean() < 0.05
    assert np.all(plant.counted["top"][plant.labels["top"] >= 0])  # the primary head's all count
    ident = identify_head_leaves([top, side])
    assert ident.count == 2 and ident.new_in_head == [2, 0]


def test_a_leaf_only_the_side_sees_is_a_new_leaf() -> None:
    # a leaf under a wide one: the top sees none of it, the side sees its east part
    low = Ellipse([165.0, 0.0, 60.0], 30.0, 25.0)
    lid = Ellipse([150.0, 0.0, 100.0], 50.0, 45.0)
    leaves = [low, lid]
    top, side = head("top", TOP, leaves), head("side", SIDE, leaves)
    plant = leaves_over_heads([top, side])
    pts = low.samples(0.5)
    assert not seen_from(TOP, leaves, 0, pts).any()
    seen = seen_from(SIDE, leaves, 0, pts).mean() * low.area_mm2() / 100.0
    assert seen > 3.0
    hidden = [m for m in plant.leaves if m.heads == ["side"]]
    assert len(hidden) == 1
    assert hidden[0].traits.area_measured_cm2 == pytest.approx(seen, rel=0.05)


def test_covering_and_union_rules() -> None:
    leaves = [LOWER]
    top = head("top", TOP, leaves)
    lab = np.where(top.labels >= 0, 0, -1)
    # a point on the leaf is covered; the same point 20 mm under it is hidden by it
    p = np.array([[150.0, 0.0, 100.0], [150.0, 0.0, 80.0], [150.0, 0.0, 0.0]])
    assert covering_labels(p, top, lab).tolist() == [0, -1, -1]
    a = [np.array([1.0, 2.0, 3.0]), np.array([5.0, 7.0])]
    cov = [[None, np.array([True, False, True])], [np.array([True, False]), None]]
    union, added, shared, counted = union_leaf_areas(a, cov, [0, 1])
    assert union == 13.0 and added == [6.0, 7.0] and shared == 5.0
    assert counted[0].all() and counted[1].tolist() == [False, True]


def test_leaves_over_heads_refuses_mismatched_inputs(scene) -> None:
    _, top, side, _ = scene
    with pytest.raises(ValueError, match="one NDVI offset and plant mask per head"):
        leaves_over_heads([top, side], ndvi_offsets=[0.0])


@pytest.fixture(scope="module")
def two_head_traits(tmp_path_factory):
    """The fusion and traits stages on a tiny simulated two-head capture (calibrated with each
    head's truth: the geometry is exact, so the figures test the traits, not the calibration)."""
    from calibration.gauge_heads import HeadsCalibration
    from plantfuse_station.acquisition.capture import capture_once
    from plantfuse_station.config import load_station, parse_station
    from plantfuse_station.recordings.replay import load_capture
    from plantfuse_station.stages.contracts import Products, StationCalibration
    from plantfuse_station.stages.fusion import fusion_stage
    from plantfuse_station.stages.model import model_stage
    from plantfuse_station.stages.traits import traits_stage
    from sim_truth import truth_calibration
    from test_heads_fusion import TINY

    cfg = load_station(TINY)
    d = cfg.model_dump()
    d["capture"].update(scan_start_mm=60.0, scan_end_mm=180.0, scan_speed_mm_s=42.0)
    cfg = parse_station(d, str(TINY))
    tmp = tmp_path_factory.mktemp("heads_traits")
    r = capture_once(cfg, "p1", tmp, process=False)
    assert r.outcome.outcome == "completed", r.outcome.reason
    inputs = load_capture(r.mcap_path)
    cals = {n: truth_calibration(cfg.for_head(n)) for n in cfg.head_names()}
    inputs.calibration = StationCalibration(HeadsCalibration(cals).to_dict(), "test")
    inputs.options.export_cube = False
    inputs.options.min_leaf_area_mm2 = 100.0
    products = Products(tmp / "products")
    products.out_dir.mkdir()
    fusion_stage(inputs, products)
    traits_stage(inputs, products)
    model_stage(inputs, products)
    return inputs, products


def test_traits_stage_measures_the_plant_of_all_heads(two_head_traits) -> None:
    inputs, products = two_head_traits
    doc = json.loads(products.files["traits_json"].read_text())
    leaves = doc["leaves"]
    assert leaves and doc["meta"]["heads"] == ["top", "side"]
    assert all(row["view"] == -1 for row in leaves)
    heads = doc["meta"]["leaf_heads"]
    assert [h["leaf_id"] for h in heads] == [row["leaf_id"] for row in leaves]
    for h in heads:
        assert set(h["heads"]) <= {"top", "side"} and h["heads"]
        assert sum(h["area_added_by_head_cm2"].values()) <= sum(h["area_by_head_cm2"].values())
    # each head alone stays as a diagnostic
    for n in ("top", "side"):
        assert products.files[f"traits_head_{n}_json"].exists()
    plant = products.metrics["plant"]
    assert plant["heads"] == ["top", "side"]
    total = sum(r["area_cm2"] for r in leaves)  # the table rounds each leaf to 0.01 cm2
    assert plant["plant_area_cm2"] == pytest.approx(total, abs=0.006 * len(leaves))
    alone = plant["plant_area_by_head_alone_cm2"]
    measured = sum(r["area_measured_cm2"] for r in leaves)
    assert measured <= alone["top"] + alone["side"] - plant["plant_area_shared_cm2"] + 0.01
    assert measured >= alone["top"] - 0.01  # nothing the top saw is lost
    # per-point provenance on every head's cloud
    for n, cloud in products.data.head_clouds.items():
        c = cloud if n != "top" else products.data.clouds[0]
        assert {"leaf_id", "head_leaf_id", "leaf_area_counted"} <= set(c.attributes)
        assert not np.any(c.attributes["leaf_area_counted"] & (c.attributes["leaf_id"] < 0))


def test_the_model_meshes_each_patch_once_with_its_head(two_head_traits) -> None:
    _, products = two_head_traits
    model = products.data.model
    top = products.data.clouds[0]
    side = products.data.head_clouds["side"]
    counted = side.attributes["leaf_area_counted"]
    # the primary head's plant and the side's leaf surface the top did not see, nothing twice
    assert len(model) == int(top.attributes["plant"].sum()) + int(counted.sum())
    assert int((model.head == 0).sum()) == int(top.attributes["plant"].sum())
    assert int((model.head == 1).sum()) == int(counted.sum())
    assert products.metrics["plant_model"]["heads"] == ([0, 1] if counted.any() else [0])
    assert products.files["plant_model_ply"].exists()


def _depth_image(cloud: SpectralCloud) -> np.ndarray:
    """The depth frame a rendered cloud stands for (z along the sensor's axis; NaN no return)."""
    from processing.segmentation import depth_frame_points

    z = np.full(cloud.grid_shape, np.nan)
    z[cloud.grid_index[:, 0], cloud.grid_index[:, 1]] = depth_frame_points(cloud)[:, 2]
    return z


def head_missing(name: str, pose: Pose, leaves: list[Ellipse], drop) -> HeadLeaves:
    """A head whose fusion dropped the points ``drop(points, obj)`` selects (its line camera did
    not see them), with the whole depth frame its depth sensor took."""
    cloud, obj = render(pose, leaves)
    depth = _depth_image(cloud)
    keep = ~drop(cloud.points_mm, obj)
    cut = SpectralCloud(
        points_mm=cloud.points_mm[keep],
        spectra=cloud.spectra[keep],
        wavelengths_nm=WL,
        grid_index=cloud.grid_index[keep],
        grid_shape=cloud.grid_shape,
        quantity="reflectance",
        frame="station",
        depth_pose_station=pose,
        depth_intrinsics=INTR,
    )
    plant = plant_mask(cut)
    cut.attributes["plant"] = plant
    return HeadLeaves(name, cut, label_leaves(cut, plant), 0.0, depth_mm=depth)


def test_surface_only_the_sides_depth_saw_is_counted_once() -> None:
    """Issue 25: the side's depth sensor sees a part of the lower leaf hidden from the top that
    its own line camera does not (fusion dropped those points); the top's line camera misses a
    strip of the upper leaf that its depth sensor sees. Each head's depth frame measures what its
    spectral camera missed: the hidden part is counted (from the side's depth), the strip once
    (the top's depth counted it; the side's points there add nothing)."""
    leaves = [LOWER, UPPER]

    def side_drop(p: np.ndarray, obj: np.ndarray) -> np.ndarray:
        return (obj == 0) & ~seen_from(TOP, leaves, 0, p)

    def top_drop(p: np.ndarray, obj: np.ndarray) -> np.ndarray:
        return (obj == 1) & (p[:, 0] < 85.0)

    top = head_missing("top", TOP, leaves, top_drop)
    side = head_missing("side", SIDE, leaves, side_drop)
    side_cloud, side_obj = render(SIDE, leaves)
    assert side_drop(side_cloud.points_mm, side_obj).sum() > 100  # the side misses a real part
    pts = LOWER.samples(0.5)
    by_top, by_side = seen_from(TOP, leaves, 0, pts), seen_from(SIDE, leaves, 0, pts)
    true_lower = LOWER.area_mm2() / 100.0
    seen_any, seen_top = (by_top | by_side).mean() * true_lower, by_top.mean() * true_lower
    plant = leaves_over_heads([top, side])
    lower, upper = _leaf_at(plant, LOWER.c), _leaf_at(plant, UPPER.c)
    assert len(plant.leaves) == 2
    assert lower.traits.area_measured_cm2 == pytest.approx(seen_any, rel=0.04)
    assert lower.added_by_head_cm2["side"] == pytest.approx(seen_any - seen_top, rel=0.25)
    true_upper = UPPER.area_mm2() / 100.0
    assert upper.traits.area_measured_cm2 == pytest.approx(true_upper, rel=0.03)
    assert upper.added_by_head_cm2["side"] < 0.02 * true_upper  # the strip is not counted twice
    # without the depth frames (the fused clouds alone) the hidden part is missing
    blind = leaves_over_heads(
        [HeadLeaves(h.name, h.cloud, h.labels, h.stage_mm) for h in (top, side)]
    )
    assert _leaf_at(blind, LOWER.c).traits.area_measured_cm2 < seen_any - 0.5 * (
        seen_any - seen_top
    )
    # (the strip the top's camera missed the side's points fill there: counted once either way)
    assert _leaf_at(blind, UPPER.c).traits.area_measured_cm2 == pytest.approx(true_upper, rel=0.03)


def test_a_leaf_the_tops_segmentation_left_out_is_measured_from_both_heads() -> None:
    """The side's segment of a leaf the top saw but did not segment (its labels -1 there, as a
    steep leaf broken into pieces below the size filter) is a new leaf, and the top's plant
    points it covers join it: the leaf is measured once, from both heads."""
    leaves = [LOWER, UPPER]
    top = head("top", TOP, leaves)
    side = head("side", SIDE, leaves)
    _, obj = render(TOP, leaves)
    upper_top = top.labels[obj == 1]
    gone = np.isin(top.labels, np.unique(upper_top[upper_top >= 0]))
    assert gone.sum() > 0.9 * (obj == 1).sum()
    top = HeadLeaves("top", top.cloud, np.where(gone, -1, top.labels), 0.0)
    plant = leaves_over_heads([top, side], plant_masks=[top.cloud.attributes["plant"], None])
    upper = _leaf_at(plant, UPPER.c)
    assert upper.heads == ["top", "side"]  # the top measures it too
    true = UPPER.area_mm2() / 100.0
    assert upper.measured_by_head_cm2["top"] > 0.9 * true
    assert upper.traits.area_measured_cm2 == pytest.approx(true, rel=0.04)
    assert len(plant.leaves) == 2
