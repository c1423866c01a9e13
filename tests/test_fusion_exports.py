"""Exports read back by the tools users open them with: Open3D and plyfile (PLY), Spectral
Python and our own reader (ENVI), csv/json (traits), PNG, and the Foxglove PointCloud bytes."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from processing.cloud import SpectralCloud
from processing.export import (
    envi_header,
    parse_ply_wavelengths,
    ply_band_properties,
    ply_scalar_properties,
    ply_sidecar_path,
    pointcloud_message,
    read_envi,
    write_envi,
    write_ply,
    write_quicklook,
)
from processing.trait_products import write_leaf_traits
from processing.traits import LeafTraits


def small_cloud(n=500, bands=7, normals=False):
    rng = np.random.default_rng(3)
    pts = rng.uniform(-100, 100, (n, 3))
    spectra = rng.uniform(0, 4000, (n, bands)).astype(np.float32)
    nrm = rng.normal(size=(n, 3)) if normals else None
    if nrm is not None:
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return SpectralCloud(pts, spectra, np.linspace(450, 950, bands), normals=nrm, frame="station")


def test_ply_reads_back_in_open3d_and_plyfile(tmp_path) -> None:
    import open3d as o3d
    import plyfile

    cloud = small_cloud(normals=True)
    ndvi = np.linspace(-1, 1, len(cloud)).astype(np.float32)
    leaf = np.arange(len(cloud)) % 4 - 1
    path = write_ply(tmp_path / "c.ply", cloud, {"ndvi": ndvi, "leaf_id": leaf})
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    pc = o3d.io.read_point_cloud(str(path))
    assert len(pc.points) == len(cloud) and pc.has_colors() and pc.has_normals()
    np.testing.assert_allclose(np.asarray(pc.points), cloud.points_mm, atol=1e-4)
    ply = plyfile.PlyData.read(str(path))
    v = ply["vertex"].data
    np.testing.assert_allclose(v["scalar_ndvi"], ndvi)  # CloudCompare's scalar field convention
    assert np.array_equal(v["scalar_leaf_id"], leaf)
    got = np.stack([v[f"scalar_band_{k:03d}"] for k in range(7)], 1)
    np.testing.assert_allclose(got, cloud.spectra)
    np.testing.assert_allclose(
        parse_ply_wavelengths(ply.comments, 7), cloud.wavelengths_nm, atol=1e-3
    )
    side = json.loads(ply_sidecar_path(path).read_text())
    assert [b["property"] for b in side["bands"]] == [f"scalar_band_{k:03d}" for k in range(7)]
    assert side["scalars"] == {"ndvi": "scalar_ndvi", "leaf_id": "scalar_leaf_id"}
    names = v.dtype.names
    assert ply_band_properties(names) == [b["property"] for b in side["bands"]]
    assert ply_scalar_properties(names) == side["scalars"]
    np.testing.assert_allclose([b["wavelength_nm"] for b in side["bands"]], cloud.wavelengths_nm)


def test_ply_property_lookup_reads_the_older_unprefixed_naming() -> None:
    old = ["x", "y", "z", "red", "green", "blue", "ndvi", "band_001", "band_000"]
    assert ply_band_properties(old) == ["band_000", "band_001"]
    assert ply_scalar_properties(old) == {"ndvi": "ndvi"}
    with pytest.raises(ValueError, match="band\\(s\\) \\[1\\] missing"):
        ply_band_properties(["scalar_band_000", "scalar_band_002"])
    with pytest.raises(ValueError, match="not usable"):
        write_ply(
            Path("/nonexistent/c.ply"), small_cloud(), {"band_003": np.zeros(len(small_cloud()))}
        )


def test_ply_refuses_a_scalar_of_the_wrong_length(tmp_path) -> None:
    with pytest.raises(ValueError, match="'ndvi' has 3 values"):
        write_ply(tmp_path / "c.ply", small_cloud(), {"ndvi": np.zeros(3)})


@pytest.mark.parametrize("interleave", ["bil", "bip", "bsq"])
def test_envi_round_trip_from_a_memmap(tmp_path, interleave) -> None:
    cube = np.random.default_rng(0).integers(0, 4096, (37, 21, 9)).astype(np.uint16)
    src = tmp_path / "src.u16"
    cube.tofile(src)
    mm = np.memmap(src, np.uint16, "r", shape=cube.shape)
    wl = np.linspace(400, 1000, 9)
    hdr, raw = write_envi(tmp_path / "cube", mm, wl, interleave=interleave, block_lines=8)
    assert raw.stat().st_size == cube.nbytes
    back, wl_back = read_envi(hdr)
    assert np.array_equal(np.asarray(back), cube)
    np.testing.assert_allclose(wl_back, wl, atol=1e-3)
    import spectral

    img = spectral.io.envi.open(str(hdr), str(raw))
    assert img.shape == cube.shape
    assert np.array_equal(np.asarray(img.load()), cube)
    np.testing.assert_allclose(img.bands.centers, wl, atol=1e-3)


def test_envi_header_names_its_fields() -> None:
    h = envi_header((10, 20, 3), np.dtype("<u2"), [500.0, 600.0, 700.0])
    assert (
        "samples = 20" in h
        and "lines = 10" in h
        and "data type = 12" in h
        and "byte order = 0" in h
    )
    assert "wavelength = {500.0000, 600.0000, 700.0000}" in h


def test_traits_csv_and_json(tmp_path) -> None:
    t = LeafTraits(0, 100, 32.2, 30.1, 63.1, [0.0, 0.8, 0.6], [1.0, 2.0, 3.0], 0.8, [10.0, 20.0])
    _, files = write_leaf_traits(
        tmp_path, "t", [t], np.array([670.0, 800.0]), capture_id="x", plant_id="p"
    )
    rows = list(csv.DictReader(open(files["csv"])))
    assert float(rows[0]["area_cm2"]) == 32.2 and float(rows[0]["mean_spectrum_800.0nm"]) == 20.0
    doc = json.loads(files["json"].read_text())
    assert doc["leaves"][0]["inclination_deg"] == 63.1 and doc["meta"]["capture_id"] == "x"


def test_quicklook_png(tmp_path) -> None:
    import matplotlib.image as mpimg

    cloud = small_cloud(bands=12)
    cube = np.random.default_rng(1).integers(0, 4000, (30, 20, 12)).astype(np.uint16)
    path = write_quicklook(
        tmp_path / "q.png",
        cube,
        np.linspace(450, 1000, 12),
        np.random.default_rng(2).uniform(500, 700, (24, 32)),
        cloud,
        np.zeros(len(cloud)),
    )
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 300


def test_foxglove_pointcloud_message_decodes() -> None:
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    cloud = small_cloud()
    ndvi = np.linspace(0, 1, len(cloud))
    msg = pointcloud_message(cloud, 1_700_000_000_123_456_789, "station", {"ndvi": ndvi}, bands=[2])
    back = PointCloud.FromString(msg.SerializeToString())
    assert (
        back.frame_id == "station" and back.timestamp.ToNanoseconds() == 1_700_000_000_123_456_789
    )
    code = {7: "<f4", 1: "u1"}
    dt = np.dtype(
        {
            "names": [f.name for f in back.fields],
            "formats": [code[f.type] for f in back.fields],
            "offsets": [f.offset for f in back.fields],
            "itemsize": back.point_stride,
        }
    )
    arr = np.frombuffer(back.data, dt)
    assert len(arr) == len(cloud)
    np.testing.assert_allclose(
        np.stack([arr["x"], arr["y"], arr["z"]], 1), cloud.points_mm / 1000, rtol=1e-6
    )
    np.testing.assert_allclose(arr["ndvi"], ndvi, rtol=1e-6)
    np.testing.assert_allclose(arr["band_002"], cloud.spectra[:, 2])
