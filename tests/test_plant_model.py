"""The plant model (processing/plant_model.py) on a small synthetic depth cloud, and its files read
by the tools users open them with: Open3D (in a subprocess) and plyfile for plant_model.ply,
CloudCompare's command line, trimesh and pygltflib for plant_model.glb, besides a structural
check of the GLB against the glTF 2.0 specification's layout."""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from model_fixtures import two_leaves
from processing.export import band_property, ply_sidecar_path, write_ply
from processing.gltf import GltfError, glb_bytes, write_glb
from processing.plant_model import (
    PlantModel,
    model_from_clouds,
    pivot_mesh,
    viewer_mesh,
)


def _model(**kw) -> PlantModel:
    return model_from_clouds([two_leaves(**kw)])


def _write(model: PlantModel, folder) -> tuple:
    ply = write_ply(
        folder / "plant_model.ply",
        model.as_cloud(),
        model.scalars(),
        rgb=model.rgb,
        faces=model.faces,
    )
    view = viewer_mesh(model)
    glb = write_glb(
        folder / "plant_model.glb",
        glb_bytes(
            view.vertices_mm,
            view.faces,
            view.normals,
            view.rgb,
            {"_SOURCE_VERTEX": view.source.astype(np.float32)},
        ),
    )
    return ply, glb, view


# ------------------------------------------------------------------------------ the mesh
def test_lattice_mesh_keeps_the_plant_points_and_never_bridges_two_leaves() -> None:
    cloud = two_leaves()
    model = model_from_clouds([cloud])
    plant = cloud.attributes["plant"]
    assert len(model) == int(plant.sum())
    np.testing.assert_array_equal(model.source_index, np.nonzero(plant)[0])
    np.testing.assert_array_equal(model.spectra, cloud.spectra[plant])
    lab = model.leaf_id[model.faces]
    assert (lab >= 0).all()  # the floor is not plant
    assert (lab[:, 0] == lab[:, 1]).all() and (lab[:, 1] == lab[:, 2]).all()
    # both leaves meshed: each one's area is its visible pixels' footprints at its depth, less
    # the half-pixel rim a mesh through pixel centres leaves out
    areas = model.leaf_areas_mm2()
    assert set(areas) == {0, 1}
    for k, z in {0: 600.0, 1: 590.0}.items():
        seen = int((cloud.attributes["leaf_id"] == k).sum()) * (z / 120.0) ** 2
        assert 0.85 * seen < areas[k] < seen, (k, areas[k], seen)
    # wound toward the sensor (at the origin of the depth frame): normals point back at it
    v = model.vertices_mm[model.faces]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    assert (np.einsum("ij,ij->i", n, -v.mean(1)) > 0).all()
    assert (np.einsum("ij,ij->i", model.normals, -model.vertices_mm) > 0).all()
    assert np.all(np.abs(np.linalg.norm(model.normals, axis=1) - 1) < 1e-5)
    # NDVI from the spectra (leaves: NIR >> red); colour from the spectra
    assert (model.ndvi > 0.5).all() and model.rgb.shape == (len(model), 3)


def test_without_leaf_labels_only_a_depth_jump_separates_the_leaves() -> None:
    """No traits (no labels): a step over the jump rule's 4 pixel footprints (20 mm at these
    5 mm pixels) is cut; the fixture's 10 mm step is not, which is why the model takes the
    traits stage's leaves."""

    def bridges(step_mm: float) -> int:
        cloud = two_leaves()
        truth = cloud.attributes.pop("leaf_id")
        upper = truth == 1
        cloud.points_mm[upper] *= (600.0 - step_mm) / 590.0
        model = model_from_clouds([cloud])
        assert (model.leaf_id == -1).all()
        t = truth[model.source_index][model.faces]
        return int(((t[:, 0] != t[:, 1]) | (t[:, 1] != t[:, 2])).sum())

    assert bridges(40.0) == 0
    assert bridges(10.0) > 0


def test_each_head_is_meshed_on_its_own_and_carried_per_vertex() -> None:
    one = _model()
    two = _model(heads=True)
    assert set(np.unique(two.head)) == {0, 1} and (one.head == 0).all()
    h = two.head[two.faces]
    assert (h[:, 0] == h[:, 1]).all() and (h[:, 1] == h[:, 2]).all()
    assert len(two.faces) < len(one.faces)  # the seam between the heads' lattices is open


def test_ball_pivoting_meshes_an_unorganised_cloud_and_cuts_faces_across_labels() -> None:
    rng = np.random.default_rng(3)
    g = np.mgrid[0:30, 0:30].reshape(2, -1).T * 2.0
    a = np.c_[g, np.zeros(len(g))]
    b = np.c_[g + [64.0, 0.0], np.full(len(g), 1.0)]  # a second leaf 4 mm beside the first
    pts = np.vstack([a, b]) + rng.normal(0, 0.05, (2 * len(g), 3))
    lab = np.r_[np.zeros(len(g), int), np.ones(len(g), int)]
    faces, spacing = pivot_mesh(pts, lab)
    assert spacing == pytest.approx(2.0, rel=0.05)
    assert len(faces) > 0.8 * 2 * 2 * 29 * 29
    fl = lab[faces]
    assert (fl[:, 0] == fl[:, 1]).all() and (fl[:, 1] == fl[:, 2]).all()


def test_viewer_mesh_decimates_a_large_model_and_ties_every_vertex_to_the_model() -> None:
    model = _model()
    small = viewer_mesh(model, max_faces=400)
    assert len(small.faces) <= 400 < len(model.faces)
    assert small.source.min() >= 0 and small.source.max() < len(model)
    d = np.linalg.norm(small.vertices_mm - model.vertices_mm[small.source], axis=1)
    assert np.median(d) < 5.0  # each viewer vertex shows a model vertex near it (~5 mm pixels)
    same = viewer_mesh(model)  # under the limit: the model's own faces, faceless vertices out
    assert len(same.faces) == len(model.faces)
    np.testing.assert_array_equal(same.vertices_mm, model.vertices_mm[same.source])


# ------------------------------------------------------------------------------ PLY
O3D_MESH = textwrap.dedent("""
    import json, sys
    import numpy as np
    import open3d as o3d
    m = o3d.io.read_triangle_mesh(sys.argv[1])
    t = o3d.t.io.read_triangle_mesh(sys.argv[1])
    print(json.dumps({"vertices": len(m.vertices), "faces": len(m.triangles),
        "normals": m.has_vertex_normals(), "colors": m.has_vertex_colors(),
        "xyz": np.asarray(m.vertices)[:5].tolist(), "tri": np.asarray(m.triangles)[:5].tolist(),
        "tensor_faces": int(t.triangle.indices.shape[0])}))
""")


def test_plant_model_ply_reads_in_open3d_as_a_triangle_mesh_and_in_plyfile_with_its_bands(
    tmp_path,
) -> None:
    import plyfile

    model = _model(bands=582)
    ply, _, _ = _write(model, tmp_path)
    proc = subprocess.run(
        [sys.executable, "-c", O3D_MESH, str(ply)], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["vertices"] == len(model) and got["faces"] == got["tensor_faces"] == len(model.faces)
    assert got["normals"] and got["colors"]
    np.testing.assert_allclose(got["xyz"], model.vertices_mm[:5], atol=1e-3)
    np.testing.assert_array_equal(got["tri"], model.faces[:5])

    data = plyfile.PlyData.read(str(ply))
    v, f = data["vertex"].data, data["face"].data
    assert len(v) == len(model) and len(f) == len(model.faces)
    np.testing.assert_array_equal(np.stack(f["vertex_indices"]), model.faces)
    spectra = np.stack([v[band_property(k)] for k in range(582)], 1)
    np.testing.assert_array_equal(spectra, model.spectra)
    for name in ("ndvi", "leaf_id", "head", "view"):
        np.testing.assert_allclose(v[f"scalar_{name}"], model.scalars()[name])
    side = json.loads(ply_sidecar_path(ply).read_text())
    assert side["faces"] == len(model.faces) and side["points"] == len(model)
    assert len(side["bands"]) == 582


CLOUDCOMPARE = shutil.which("CloudCompare")


@pytest.mark.skipif(
    CLOUDCOMPARE is None,
    reason="CloudCompare is not installed (Debian package cloudcompare; scripts/setup.sh installs it)",
)
def test_cloudcompare_opens_the_plant_model_as_a_mesh(tmp_path) -> None:
    """CloudCompare's command line (offscreen) loads plant_model.ply as a mesh and saves it as an
    ASCII PLY: the same vertices and faces come out, and every band and scalar as a scalar field
    of the mesh's vertices, with its values."""
    import plyfile

    model = _model()
    ply, _, _ = _write(model, tmp_path)
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen", "HOME": str(tmp_path)}
    out = tmp_path / "mesh_cc.ply"
    proc = subprocess.run(
        [
            CLOUDCOMPARE,
            "-SILENT",
            "-AUTO_SAVE",
            "OFF",
            "-O",
            str(ply),
            "-M_EXPORT_FMT",
            "PLY",
            "-PLY_EXPORT_FMT",
            "ASCII",
            "-SAVE_MESHES",
            "FILE",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
        cwd=tmp_path,
    )
    assert proc.returncode == 0 and out.exists(), (proc.returncode, proc.stdout[-2000:])
    got = plyfile.PlyData.read(str(out))
    v, f = got["vertex"].data, got["face"].data
    assert len(v) == len(model) and len(f) == len(model.faces)
    np.testing.assert_allclose(np.stack([v["x"], v["y"], v["z"]], 1), model.vertices_mm, atol=1e-3)
    np.testing.assert_array_equal(np.stack(f["vertex_indices"]), model.faces)
    for name, values in model.scalars().items():
        np.testing.assert_allclose(v[f"scalar_{name}"], values, atol=1e-5)
    spectra = np.stack([v[band_property(k)] for k in range(model.spectra.shape[1])], 1)
    np.testing.assert_allclose(spectra, model.spectra, rtol=1e-6)


# ------------------------------------------------------------------------------ GLB
def check_glb(data: bytes) -> dict:
    """The glTF 2.0 GLB layout (specification 4.4) and accessor bounds, checked on the bytes:
    returns the JSON document."""
    magic, version, length = struct.unpack_from("<III", data, 0)
    assert magic == 0x46546C67 and version == 2 and length == len(data)
    jlen, jtype = struct.unpack_from("<II", data, 12)
    assert jtype == 0x4E4F534A and jlen % 4 == 0
    doc = json.loads(data[20 : 20 + jlen])
    blen, btype = struct.unpack_from("<II", data, 20 + jlen)
    assert btype == 0x004E4942 and blen % 4 == 0 and 28 + jlen + blen == len(data)
    binary = data[28 + jlen :]
    assert doc["asset"]["version"] == "2.0" and doc["buffers"][0]["byteLength"] <= blen
    size = {5126: 4, 5121: 1, 5123: 2, 5125: 4}
    comps = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}
    for k, a in enumerate(doc["accessors"]):
        view = doc["bufferViews"][a["bufferView"]]
        assert view["byteOffset"] % 4 == 0
        assert view["byteOffset"] + view["byteLength"] <= doc["buffers"][0]["byteLength"]
        need = a.get("byteOffset", 0) + a["count"] * comps[a["type"]] * size[a["componentType"]]
        assert need <= view["byteLength"], k
    prim = doc["meshes"][0]["primitives"][0]
    pos = doc["accessors"][prim["attributes"]["POSITION"]]
    view = doc["bufferViews"][pos["bufferView"]]
    p = np.frombuffer(binary, "<f4", pos["count"] * 3, view["byteOffset"]).reshape(-1, 3)
    np.testing.assert_allclose(p.min(0), pos["min"], rtol=1e-6)
    np.testing.assert_allclose(p.max(0), pos["max"], rtol=1e-6)
    idx = doc["accessors"][prim["indices"]]
    iv = doc["bufferViews"][idx["bufferView"]]
    dt = "<u2" if idx["componentType"] == 5123 else "<u4"
    ind = np.frombuffer(binary, dt, idx["count"], iv["byteOffset"])
    assert idx["count"] % 3 == 0 and int(ind.max()) < pos["count"] and iv["target"] == 34963
    for name, acc in prim["attributes"].items():
        assert doc["accessors"][acc]["count"] == pos["count"], name
    return doc


def test_plant_model_glb_is_valid_gltf_that_trimesh_and_pygltflib_load(tmp_path) -> None:
    import pygltflib
    import trimesh

    model = _model()
    _, glb, view = _write(model, tmp_path)
    doc = check_glb(glb.read_bytes())
    attrs = doc["meshes"][0]["primitives"][0]["attributes"]
    assert set(attrs) == {"POSITION", "NORMAL", "COLOR_0", "_SOURCE_VERTEX"}

    scene = trimesh.load(str(glb))
    (mesh,) = scene.geometry.values()
    assert len(mesh.vertices) == len(view.vertices_mm) and len(mesh.faces) == len(view.faces)
    colours = np.asarray(mesh.visual.vertex_colors)[:, :3]
    np.testing.assert_array_equal(colours, view.rgb)
    np.testing.assert_allclose(np.asarray(mesh.vertices), view.vertices_mm / 1000.0, atol=1e-6)
    # the node turns the station's +Z up into glTF's +Y up
    up = np.asarray(scene.to_geometry().vertices)
    np.testing.assert_allclose(up[:, 1], view.vertices_mm[:, 2] / 1000.0, atol=1e-6)

    g = pygltflib.GLTF2().load(str(glb))
    prim = g.meshes[0].primitives[0]
    assert g.accessors[prim.attributes.POSITION].count == len(view.vertices_mm)
    assert g.accessors[prim.indices].count == 3 * len(view.faces)
    assert g.accessors[prim.attributes.COLOR_0].normalized is True


def test_glb_uses_32_bit_indices_past_65535_vertices_and_refuses_bad_meshes() -> None:
    n = 70_000
    pos = np.c_[np.arange(n), np.zeros(n), np.zeros(n)].astype(float)
    tri = np.c_[np.arange(n - 2), np.arange(1, n - 1), np.arange(2, n)]
    doc = check_glb(glb_bytes(pos, tri))
    idx = doc["accessors"][doc["meshes"][0]["primitives"][0]["indices"]]
    assert idx["componentType"] == 5125
    with pytest.raises(GltfError, match="outside"):
        glb_bytes(pos[:10], tri[:10])
    with pytest.raises(GltfError, match="start with '_'"):
        glb_bytes(pos, tri, attributes={"SOURCE": np.zeros(n)})
    with pytest.raises(GltfError, match="finite"):
        glb_bytes(np.full((3, 3), np.nan), [[0, 1, 2]])


# ------------------------------------------------------------------------------ the stage
def test_model_stage_writes_its_products_and_names_a_missing_merge(tmp_path, pushbroom_cfg) -> None:
    from plantfuse_station.stages.fusion import StageInputError
    from plantfuse_station.stages.model import model_stage
    from plantfuse_station.stages.pipeline import CaptureInputs, Products, plan_problems

    inputs = CaptureInputs("cap-1", pushbroom_cfg, None, "pushbroom", plant_id="p")
    products = Products(tmp_path)
    products.data.clouds = [two_leaves()]
    model_stage(inputs, products)
    assert {"plant_model_ply", "plant_model_ply_bands", "plant_model_glb"} <= set(products.files)
    m = products.metrics["plant_model"]
    assert m["vertices"] == len(products.data.model) and m["heads"] == [0]
    assert (
        m["viewer_decimation"] == 1.0
        and m["glb_bytes"] == products.files["plant_model_glb"].stat().st_size
    )
    snap = CaptureInputs("cap-2", pushbroom_cfg, None, "snapshot")
    with pytest.raises(StageInputError, match="multiview stage must run before the model"):
        model_stage(snap, products)
    # the stations' stage lists put it after the traits, whose leaves it takes
    assert plan_problems(["fusion", "correction", "traits", "model"], "pushbroom") == []
    assert plan_problems(["model"], "pushbroom") == [
        "stage 'model' needs 'clouds' (point clouds), which no stage before it gives "
        "(given by: correction, fusion, registration)"
    ]
