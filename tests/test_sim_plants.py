"""Generated plants: each plant id is its own plant with its own noise, leaves have PROSPECT-D
spectra whose biochemistry varies, and the same id gives the same plant again."""

from __future__ import annotations

import numpy as np

from conftest import CONFIGS
from drivers.sim.leaf_optics import LeafBiochemistry, parse_name, reflectance, spectrum_name
from drivers.sim.plants import draw_plant, plant_scene, plant_seed
from drivers.sim.spectra import SPECTRA
from drivers.sim.world import SimWorld
from plantfuse_station.config import load_station


def test_prospect_leaf_reflectance_responds_to_chlorophyll_and_water() -> None:
    wl = np.array([550.0, 675.0, 800.0, 1450.0])
    pale = reflectance(LeafBiochemistry(cab=15.0), wl)
    dark = reflectance(LeafBiochemistry(cab=70.0), wl)
    assert dark[0] < pale[0] and dark[1] < pale[1]  # chlorophyll absorbs green and red
    assert abs(dark[2] - pale[2]) < 0.02  # not the NIR plateau
    wet = reflectance(LeafBiochemistry(cw=0.03), wl)
    dry = reflectance(LeafBiochemistry(cw=0.005), wl)
    assert wet[3] < dry[3] - 0.05  # the 1450 nm water band
    assert 0.3 < pale[2] < 0.6


def test_spectrum_names_round_trip_and_resolve_in_the_renderers_table() -> None:
    bio = LeafBiochemistry(n=1.7, cab=33.25, car=7.5, ant=0.4, cw=0.011, cm=0.0061)
    name = spectrum_name(bio)
    assert parse_name(name) == bio
    wl = np.linspace(400, 1000, 7)
    np.testing.assert_allclose(SPECTRA[name](wl), reflectance(bio, wl))
    try:
        SPECTRA["no-such-spectrum"]
    except KeyError:
        pass
    else:
        raise AssertionError("unknown spectrum names must raise KeyError")


def test_plants_differ_between_ids_and_repeat_for_one_id() -> None:
    a, b = draw_plant(plant_seed(0, "p-01")), draw_plant(plant_seed(0, "p-02"))
    assert a == draw_plant(plant_seed(0, "p-01"))
    assert a != b
    draws = [draw_plant(plant_seed(0, f"p-{k:02d}")) for k in range(12)]
    counts = {len(d.leaves) for d in draws}
    assert len(counts) >= 3
    assert np.ptp([d.pot_height_mm for d in draws]) > 15
    cab = [leaf.biochemistry.cab for d in draws for leaf in d.leaves]
    assert np.std(cab) / np.mean(cab) > 0.15  # chlorophyll varies between leaves and plants
    within = [np.std([leaf.biochemistry.cab for leaf in d.leaves]) for d in draws]
    assert np.mean(within) > 0  # and within a plant
    scene = plant_scene((0.0, 0.0, 0.0), a)
    truth = scene.leaf_truth()
    assert len(truth) == len(a.leaves)
    for leaf, drawn in zip(scene.leaves(), a.leaves):
        assert parse_name(leaf.material.spectrum) == drawn.biochemistry
        assert (
            leaf.vertices[:, 2].min() > a.pot_height_mm - 40
        )  # leaves above the pot, not in the floor


def _depth_of(world: SimWorld, plant_id: str) -> np.ndarray:
    world.present_plant(plant_id)
    return world.depth_render(
        world.config.devices.depth.pose.to_pose(),
        world.config.devices.depth.intrinsics.to_intrinsics(),
        0.0,
    )["depth_mm"]


def test_world_presents_each_plant_id_and_reseeds_noise() -> None:
    cfg = load_station(CONFIGS / "pushbroom.sim.yaml")
    sim = cfg.simulation or __import__("drivers.sim.settings", fromlist=["x"]).SimulationConfig()
    cfg = cfg.model_copy(update={"simulation": sim.model_copy(update={"plants": "per_id"})})
    world = SimWorld.from_config(cfg)
    extra = world.device_rng()
    d1 = _depth_of(world, "p-01")
    n1 = extra.standard_normal(4)
    d2 = _depth_of(world, "p-02")
    n2 = extra.standard_normal(4)
    assert np.nanmax(np.abs(np.nan_to_num(d1) - np.nan_to_num(d2))) > 10
    d1b = _depth_of(world, "p-01")
    n1b = extra.standard_normal(4)
    np.testing.assert_array_equal(np.nan_to_num(d1), np.nan_to_num(d1b))
    np.testing.assert_array_equal(n1, n1b)
    assert not np.array_equal(n1, n2)


def test_fixed_plants_leave_the_scene_alone() -> None:
    cfg = load_station(CONFIGS / "pushbroom.sim.yaml")
    world = SimWorld.from_config(cfg)
    scene = world.scene
    world.present_plant("anything")
    assert world.scene is scene


def test_a_reference_rig_in_front_of_the_station_is_not_replaced_by_a_plant() -> None:
    cfg = load_station(CONFIGS / "pushbroom.sim.yaml")
    cfg = cfg.model_copy(
        update={"simulation": cfg.simulation.model_copy(update={"plants": "per_id"})}
    )
    world = SimWorld.from_config(cfg)
    world.set_reference_rig_position(0)
    rig = world.scene
    world.present_plant("reference-00")
    assert world.scene is rig


def test_generated_leaves_never_pass_through_each_other() -> None:
    """Issue 16: about one leaf pair in three interpenetrated before the generator checked it, and
    the depth surface ran from one leaf into the other without a step."""
    from drivers.sim.plants import LEAF_CLEARANCE_MM, blades_collide, leaf_mesh

    for seed in (0, 7):
        for k in range(1, 9):
            draw = draw_plant(plant_seed(seed, f"e2e-plant-{k:02d}"))
            assert len(draw.leaves) >= 3
            meshes = [leaf_mesh((0.0, 0.0, 0.0), leaf) for leaf in draw.leaves]
            for i in range(len(meshes)):
                for j in range(i + 1, len(meshes)):
                    assert not blades_collide(meshes[i], meshes[j], 0.9 * LEAF_CLEARANCE_MM), (
                        seed,
                        k,
                        i,
                        j,
                    )


def test_blade_collision_sees_crossing_and_near_blades() -> None:
    from drivers.sim.plants import blades_collide
    from drivers.sim.scene import plane_mesh

    flat = plane_mesh(-20, -20, 20, 20, 0.0)
    assert not blades_collide(flat, plane_mesh(-20, -20, 20, 20, 5.0), 1.0)
    assert blades_collide(flat, plane_mesh(-20, -20, 20, 20, 0.5), 1.0)
    v, t = plane_mesh(-20, -20, 20, 20, 0.0)
    upright = (
        v[:, [0, 2, 1]] + np.array([0.0, 0.0, -10.0]),
        t,
    )  # a vertical blade through the flat one
    assert blades_collide(flat, upright, 0.0)
    assert not blades_collide(flat, (upright[0] + np.array([100.0, 0.0, 0.0]), t), 1.0)
