"""Registration against the simulated snapshot station (reduced resolution config): the
simulation's camera truth gives the true colour -> snapshot mapping of every plant pixel."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.sim.pairs import simulate_pair
from drivers.sim.timeloop import run
from drivers.sim.truth import station_truth
from drivers.sim.world import SimWorld
from plantfuse_station.config import load_station
from plantfuse_station.stages.pipeline import (
    CaptureInputs,
    SnapshotView,
    StageOptions,
    StationCalibration,
    available_stages,
    run_pipeline,
)
from plantfuse_station.acquisition.station import build_station
from processing.registration import RegistrationParams, baselines, register_view
from processing.registration.metrics import end_point_error
from processing.registration.pointcloud import bilinear
from processing.registration.register import registered_ssim

CONFIG = Path(__file__).parent / "configs" / "registration_snapshot.yaml"
ANGLES = (0.0, 120.0)


@pytest.fixture(scope="module")
def cfg():
    return load_station(CONFIG)


@pytest.fixture(scope="module")
def pairs(cfg):
    world = SimWorld.from_config(cfg)
    return [simulate_pair(world, a, seed=i) for i, a in enumerate(ANGLES)]


def _register(pair, **kw):
    r, s = pair.rgbd, pair.spectral
    return register_view(
        r.color, r.depth_mm, s.cube, s.wavelengths_nm, r.intrinsics, s.intrinsics, **kw
    )


def test_truth_has_parallax_and_occlusion(pairs):
    for p in pairs:
        vis = p.plant_mask & np.isfinite(p.true_mapping[..., 0])
        assert (
            0.7 < vis.sum() / p.plant_mask.sum() < 1.0
        )  # some plant is hidden from the snapshot camera
        q = p.true_mapping[vis]
        assert (q[:, 0] >= -0.5).all() and (q[:, 0] <= p.spectral.cube.shape[1] - 0.5).all()
        # the cameras are 55 mm apart: the disparity varies over the plant by more than a pixel
        cols = np.nonzero(vis)[1]
        disparity = q[:, 0] - cols * p.spectral.intrinsics.fx / p.rgbd.intrinsics.fx
        assert np.ptp(disparity) > 1.5


def test_proposed_versus_baselines(pairs):
    rows = {}
    for name, kw in {
        "depth": {},
        "paper": {"params": RegistrationParams(depth_model=False, depth_refine=False)},
        "feature": {"method": baselines.feature_only},
        "intensity": {"method": baselines.intensity},
    }.items():
        epe, ssim = [], []
        for p in pairs:
            vr = _register(p, **kw)
            e = end_point_error(vr.registration.mapping(), p.true_mapping, p.plant_mask)
            epe.append(e.mean())
            pr = vr.prepared
            ssim.append(
                registered_ssim(vr.registration, pr.fixed, pr.moving, pr.fixed_mask, pr.moving_mask)
            )
        rows[name] = (np.mean(epe), np.mean(ssim), max(epe))
    print(rows)
    assert rows["depth"][0] <= 0.5 and rows["depth"][2] < 0.7, rows["depth"]
    assert rows["depth"][0] < min(rows[k][0] for k in ("paper", "feature", "intensity"))
    # the paper's method wins on its own criterion, SSIM (Demons fits intensities: higher SSIM
    # than the geometrically better depth-aware result; see benchmarks/bench_registration.py)
    assert rows["paper"][1] >= 0.9 and rows["paper"][1] > rows["depth"][1]
    # Demons adds to its feature-based coarse step; on these two reduced pairs the intensity
    # baseline scores as high (the full-size table, python -m benchmarks registration, has the
    # paper's ordering: 0.945 against 0.917 intensity, 0.908 feature-only)
    assert rows["paper"][1] > rows["feature"][1]


def test_scorer_restricts_both_images_to_the_fixed_plant_mask(pairs):
    """With the moving image's own mask, SSIM windows on the plant's edge see background that the
    snapshot camera sees covered by a leaf (parallax): the true mapping itself is penalised."""
    from processing.registration.result import Registration, WorkGrid

    for p in pairs:
        r, s = p.rgbd, p.spectral
        vr = _register(p, params=RegistrationParams(demons=False, depth_refine=False))
        pr = vr.prepared
        h, w = r.depth_mm.shape
        truth = Registration(
            "truth",
            np.eye(3),
            WorkGrid((1.0, 1.0), (0, 0), (h, w)),
            (h, w),
            s.cube.shape[:2],
            coarse_map=p.projected_mapping,
        )
        fixed = registered_ssim(truth, pr.fixed, pr.moving, pr.fixed_mask, pr.moving_mask)
        own = registered_ssim(
            truth, pr.fixed, pr.moving, pr.fixed_mask, pr.moving_mask, masks="own"
        )
        assert fixed > own + 0.05, (fixed, own)
        # a mapping one pixel off scores lower than the truth under the default scorer
        off = Registration(
            "off",
            np.eye(3),
            truth.grid,
            (h, w),
            s.cube.shape[:2],
            coarse_map=p.projected_mapping + np.float32(1.0),
        )
        assert (
            registered_ssim(off, pr.fixed, pr.moving, pr.fixed_mask, pr.moving_mask) < fixed - 0.01
        )
    with pytest.raises(ValueError, match="masks is 'both'"):
        registered_ssim(truth, pr.fixed, pr.moving, pr.fixed_mask, pr.moving_mask, masks="both")


def test_camera_model_in_the_adaptive_search(pairs):
    from processing.registration.coarse import CoarseParams

    # PnP needs >= 6 matched keypoints with depth: the 120 deg view has them at this resolution
    # (the 0 deg view does not, which is why the camera model is not in the default search)
    p = pairs[1]
    params = RegistrationParams(
        coarse=CoarseParams(models=("camera",)), demons=False, depth_refine=False
    )
    vr = _register(p, params=params)
    reg = vr.registration
    assert (
        reg.info["coarse_model"] == "camera"
        and reg.coarse_map is not None
        and "moving_pose" in reg.info
    )
    e = end_point_error(reg.mapping(), p.true_mapping, p.plant_mask)
    assert e.mean() < 1.0, e.mean()


def _inputs(cfg, pairs, calibration=None, views=None):
    views = views or [SnapshotView(p.angle_deg, p.rgbd, p.spectral) for p in pairs]
    return CaptureInputs(
        "cap-test",
        cfg,
        None if calibration is None else StationCalibration(calibration),
        "snapshot",
        views=views,
    )


def test_stage_clouds_carry_the_true_spectra(cfg, pairs, tmp_path):
    assert "registration" in available_stages()
    pose = station_truth(cfg).depth_pose  # test-only: stands in for a calibrated RGB-D pose
    inputs = _inputs(cfg, pairs, {"rgbd_to_station": pose.to_dict()})
    # by default two views keep their own fits (a joint fit over two is worse on average) ...
    default = run_pipeline(inputs, tmp_path / "default", ["registration"])
    assert default.errors == {}, default.errors
    assert "joint_min_views 4" in default.metrics["registration"]["joint"]["reason"]
    assert all(v["method"] == "sift-demons-depth" for v in default.metrics["registration"]["views"])
    # ... the joint fit, asked for (the stage options), over these two
    import dataclasses

    products = run_pipeline(
        dataclasses.replace(
            inputs, options=StageOptions(registration=RegistrationParams(joint_min_views=2))
        ),
        tmp_path,
        ["registration"],
    )
    assert products.errors == {}, products.errors
    clouds = products.data.clouds
    assert all(c.view_origin_stand_in and c.dark_subtracted_dn == 0.0 for c in clouds)
    assert [c.view_id for c in clouds] == [0, 1]
    rep = products.metrics["registration"]
    assert rep["registered"] == 2 and rep["failed"] == 0 and np.isfinite(rep["ssim_mean"])
    # one camera model for both views (the cameras are rigidly mounted together)
    assert rep["joint"]["joint"] and rep["joint"]["views"] == 2
    assert all(v["method"] == "sift-demons-depth-joint" for v in rep["views"])
    for cloud, p, reg in zip(clouds, pairs, products.data.registrations):
        e = end_point_error(reg.mapping(), p.true_mapping, p.plant_mask)
        assert e.mean() < 0.3, e.mean()
    assert np.isfinite(rep["joint"]["ecc"]) and min(rep["joint"]["covisible_px"]) > 100
    for cloud, p in zip(clouds, pairs):
        assert cloud.frame == "station" and cloud.meta["angle_deg"] == p.angle_deg
        assert cloud.spectra.shape == (len(cloud), 25) and len(cloud) > 500
        rows, cols = cloud.grid_index.T
        truth = p.true_mapping[rows, cols]
        ok = np.isfinite(truth).all(1)
        assert ok.mean() > 0.8
        expected = bilinear(p.spectral.cube.astype(np.float32), truth[ok].astype(float))
        rel = np.abs(cloud.spectra[ok] - expected) / np.maximum(expected, 50.0)
        assert np.median(rel) < 0.03, np.median(rel)
        # points: the RGB-D depth back-projected into the station frame
        cam = pose.inverse().apply(cloud.points_mm)
        assert np.allclose(cam[:, 2], p.rgbd.depth_mm[rows, cols], rtol=1e-5)
        assert np.allclose(
            cloud.view_origin_mm, pose.translation
        )  # the RGB-D centre (see pointcloud.py)
        ply = products.files[f"cloud_ply_view{cloud.view_id:02d}"]
        head, body = ply.read_bytes().split(b"end_header\n", 1)
        assert (
            b"element vertex %d" % len(cloud) in head and b"property float scalar_band_024" in head
        )
        assert b"property int scalar_row" in head and b"property float scalar_ndvi" in head
        import open3d as o3d

        pc = o3d.io.read_point_cloud(str(ply))
        assert len(pc.points) == len(cloud) and pc.has_colors()


def test_stage_reports_bad_views_and_fails_when_none_registers(cfg, pairs, tmp_path):
    good = pairs[0]
    dark = SnapshotView(
        5.0,
        type(good.rgbd)(
            good.rgbd.depth_mm, good.rgbd.intrinsics, 0, color=np.zeros_like(good.rgbd.color)
        ),
        good.spectral,
    )
    nocolor = SnapshotView(
        6.0, type(good.rgbd)(good.rgbd.depth_mm, good.rgbd.intrinsics, 0), good.spectral
    )
    ok = SnapshotView(good.angle_deg, good.rgbd, good.spectral)
    products = run_pipeline(
        _inputs(cfg, pairs, views=[dark, ok, nocolor]), tmp_path, ["registration"]
    )
    rep = products.metrics["registration"]
    assert rep["registered"] == 1 and rep["failed"] == 2
    assert "no plant pixels in the RGB-D frame" in rep["views"][0]["error"]
    assert "no colour" in rep["views"][2]["error"]
    assert [c.view_id for c in products.data.clouds] == [1]
    assert rep["joint"]["joint"] is False  # one view left: nothing to share
    products = run_pipeline(_inputs(cfg, pairs, views=[dark]), tmp_path, ["registration"])
    assert "no view registered" in products.errors["registration"]
    pb = CaptureInputs("x", cfg, None, "pushbroom")
    assert "snapshot" in run_pipeline(pb, tmp_path, ["registration"]).errors["registration"]
    bad_cal = _inputs(cfg, pairs[:1], {"rgbd_to_station": {"rotation": [[2, 0, 0]]}})
    assert (
        "rgbd_to_station"
        in run_pipeline(bad_cal, tmp_path, ["registration"]).errors["registration"]
    )


def test_stage_on_frames_from_the_simulated_devices(cfg, tmp_path):
    """The frames the capture sequence would record (sim devices on virtual time), one view."""
    station = build_station(cfg)

    async def capture():
        await station.connect()
        for light in station.lights:
            await light.set_on(True)
        await station.rotation.rotate_to(45.0)
        rgbd = await station.depth.capture()
        spec = await station.snapshot_camera.capture(cfg.devices.snapshot_camera.integration_ms)
        await station.close()
        return SnapshotView(45.0, rgbd, spec)

    view = run(capture())
    products = run_pipeline(_inputs(cfg, [], views=[view]), tmp_path, ["registration"])
    assert products.errors == {}, products.errors
    cloud = products.data.clouds[0]
    assert cloud.frame == "camera:rgbd" and len(cloud) > 500
    entry = products.metrics["registration"]["views"][0]
    assert (
        entry["method"] == "sift-demons-depth"
        and np.isfinite(entry["ssim"])
        and entry["ssim_demons"] > 0.85
    )


def test_joint_ecc_on_covisible_pixels_beats_the_fit_to_demons(pairs):
    """The joint camera model fitted to the Demons fields carries their occlusion-edge bias;
    ECC over the co-visible pixels removes most of it (register.py, _refine_joint_ecc)."""
    from processing.registration.register import consolidate_views

    views = [_register(p) for p in pairs]
    epe = {}
    for name, params in {
        "fit": RegistrationParams(joint_ecc_smoothing_px=()),
        "ecc": RegistrationParams(),
    }.items():
        regs, summary = consolidate_views(views, params)
        assert summary["joint"]
        epe[name] = np.mean(
            [
                end_point_error(r.mapping(), p.true_mapping, p.plant_mask).mean()
                for r, p in zip(regs, pairs)
            ]
        )
    assert "ecc" not in consolidate_views(views, RegistrationParams(joint_ecc_smoothing_px=()))[1]
    assert epe["ecc"] < 0.7 * epe["fit"], epe
