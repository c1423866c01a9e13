"""Products at the quick start's band count (582) read by the tools users open them with, not by
our own reader: Open3D (legacy and tensor API, in a subprocess, so an abort inside RPly fails the
test instead of killing pytest), plyfile, Spectral Python and GDAL for the ENVI cube."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from processing.cloud import SpectralCloud
from processing.export import (
    PLY_MAX_HEADER_LINE,
    cloud_rgb,
    parse_ply_wavelengths,
    ply_sidecar_path,
    pointcloud_message,
    write_envi,
    write_ply,
)

BANDS = 582  # the pushbroom's 400-1000 nm (quick start: 911 lines x 782 pixels x 582 bands)
POINTS = 20_000
PICK = [0, 1, 4_321, 12_345, POINTS - 1]


def quickstart_cloud() -> SpectralCloud:
    rng = np.random.default_rng(19)
    pts = rng.uniform(-150, 150, (POINTS, 3))
    nrm = rng.normal(size=(POINTS, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    spectra = rng.uniform(0, 4095, (POINTS, BANDS)).astype(np.float32)
    wl = np.linspace(400.0, 1000.0, BANDS)
    return SpectralCloud(pts, spectra, wl, normals=nrm, frame="station")


O3D_READER = textwrap.dedent("""
    import json, sys
    import numpy as np
    import open3d as o3d
    path, pick = sys.argv[1], json.loads(sys.argv[2])
    pc = o3d.io.read_point_cloud(path)
    t = o3d.t.io.read_point_cloud(path)
    bands = sorted(k for k in t.point if k.startswith("scalar_band_"))
    out = {"legacy_points": len(pc.points), "legacy_normals": pc.has_normals(), "legacy_colors": pc.has_colors(),
           "xyz": np.asarray(pc.points)[pick].tolist(), "normals": np.asarray(pc.normals)[pick].tolist(),
           "colors": np.asarray(pc.colors)[pick].tolist(),
           "tensor_points": int(t.point.positions.shape[0]), "tensor_bands": bands,
           "tensor_spectra": np.stack([t.point[b].numpy()[pick, 0] for b in bands], 1).tolist()}
    print(json.dumps(out))
""")


def test_582_band_ply_reads_in_open3d_legacy_and_tensor_and_plyfile(tmp_path) -> None:
    import plyfile

    cloud = quickstart_cloud()
    ndvi = np.linspace(-1, 1, POINTS).astype(np.float32)
    path = write_ply(tmp_path / "cloud.ply", cloud, {"ndvi": ndvi})
    header = path.read_bytes()[:200_000].split(b"end_header\n")[0].decode("ascii").splitlines()
    assert max(map(len, header)) <= PLY_MAX_HEADER_LINE < 1024  # RPly's line buffer

    proc = subprocess.run(
        [sys.executable, "-c", O3D_READER, str(path), json.dumps(PICK)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, f"Open3D exited {proc.returncode}: {proc.stderr[-2000:]}"
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["legacy_points"] == got["tensor_points"] == POINTS
    assert got["legacy_normals"] and got["legacy_colors"]
    np.testing.assert_allclose(got["xyz"], cloud.points_mm[PICK], atol=1e-4)
    np.testing.assert_allclose(got["normals"], cloud.normals[PICK], atol=1e-6)
    np.testing.assert_allclose(np.asarray(got["colors"]) * 255, cloud_rgb(cloud)[PICK], atol=0.01)
    assert got["tensor_bands"] == [f"scalar_band_{k:03d}" for k in range(BANDS)]
    np.testing.assert_array_equal(
        np.asarray(got["tensor_spectra"], np.float32), cloud.spectra[PICK]
    )

    ply = plyfile.PlyData.read(str(path))
    v = ply["vertex"].data
    assert len(v) == POINTS
    spectra = np.stack(
        [v[b["property"]][PICK] for b in json.loads(ply_sidecar_path(path).read_text())["bands"]], 1
    )
    np.testing.assert_array_equal(spectra, cloud.spectra[PICK])
    np.testing.assert_allclose(
        np.stack([v["nx"], v["ny"], v["nz"]], 1)[PICK], cloud.normals[PICK], atol=1e-6
    )
    np.testing.assert_allclose(v["scalar_ndvi"], ndvi)
    wl = parse_ply_wavelengths(ply.comments, BANDS)
    np.testing.assert_allclose(wl, cloud.wavelengths_nm, atol=5e-4)
    side = json.loads(ply_sidecar_path(path).read_text())
    assert side["ply"] == "cloud.ply" and side["points"] == POINTS and side["normals"] is True
    np.testing.assert_allclose([b["wavelength_nm"] for b in side["bands"]], cloud.wavelengths_nm)


CLOUDCOMPARE = shutil.which("CloudCompare")


@pytest.mark.skipif(
    CLOUDCOMPARE is None,
    reason="CloudCompare is not installed (Debian package cloudcompare; "
    "scripts/setup.sh installs it)",
)
def test_every_band_and_scalar_survives_cloudcompare_ascii_export(tmp_path) -> None:
    """CloudCompare's command line (offscreen) loads the PLY and writes it as ASCII: every band and
    per-point scalar must come out as a scalar field with its values, besides XYZ, RGB, normals."""
    rng = np.random.default_rng(5)
    cloud = quickstart_cloud().subset(np.arange(POINTS) < 300)
    ndvi = rng.uniform(-1, 1, len(cloud)).astype(np.float32)
    leaf = (np.arange(len(cloud)) % 5 - 1).astype(np.int32)
    path = write_ply(tmp_path / "cloud.ply", cloud, {"ndvi": ndvi, "leaf_id": leaf})
    out = tmp_path / "cloud.asc"
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen", "HOME": str(tmp_path)}
    proc = subprocess.run(
        [
            CLOUDCOMPARE,
            "-SILENT",
            "-AUTO_SAVE",
            "OFF",
            "-O",
            str(path),
            "-C_EXPORT_FMT",
            "ASC",
            "-PREC",
            "8",
            "-ADD_HEADER",
            "-SAVE_CLOUDS",
            "FILE",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
        cwd=tmp_path,
    )
    assert proc.returncode == 0 and out.exists(), (
        f"CloudCompare exited {proc.returncode}: {proc.stdout[-2000:]}"
    )
    lines = out.read_text().splitlines()
    header = lines[0].lstrip("/").split()
    table = np.array([[float(x) for x in ln.split()] for ln in lines[1:]])
    assert table.shape == (len(cloud), len(header))
    col = {name: table[:, i] for i, name in enumerate(header)}
    assert {"X", "Y", "Z", "R", "G", "B", "Nx", "Ny", "Nz", "ndvi", "leaf_id"} <= set(col)
    bands = [f"band_{k:03d}" for k in range(BANDS)]
    assert [h for h in header if h.startswith("band_")] == bands  # all 582, in band order
    np.testing.assert_allclose(
        np.stack([col["X"], col["Y"], col["Z"]], 1), cloud.points_mm, atol=1e-3
    )
    np.testing.assert_allclose(
        np.stack([col[b] for b in bands], 1), cloud.spectra, rtol=1e-6, atol=1e-3
    )
    np.testing.assert_allclose(col["ndvi"], ndvi, atol=1e-6)
    np.testing.assert_array_equal(col["leaf_id"], leaf)
    np.testing.assert_array_equal(np.stack([col["R"], col["G"], col["B"]], 1), cloud_rgb(cloud))


def test_pointcloud_message_colours_are_the_ply_colours(tmp_path) -> None:
    import plyfile

    cloud = quickstart_cloud().subset(np.arange(POINTS) < 2000)
    cloud.spectra[::7, 3] = np.nan  # a flagged reflectance point: grey in both
    path = write_ply(tmp_path / "c.ply", cloud)
    v = plyfile.PlyData.read(str(path))["vertex"].data
    msg = pointcloud_message(cloud, 1)
    off = {f.name: f.offset for f in msg.fields}
    raw = np.frombuffer(msg.data, np.uint8).reshape(-1, msg.point_stride)
    for ch in ("red", "green", "blue"):
        np.testing.assert_array_equal(raw[:, off[ch]], v[ch])
    assert (raw[::7, off["red"]] == 128).all()


def test_582_band_envi_cube_reads_in_spectral_python(tmp_path) -> None:
    import spectral

    rng = np.random.default_rng(5)
    cube = rng.integers(0, 4096, (48, 782, BANDS)).astype(
        np.uint16
    )  # (lines, pixels, bands), 782 px wide
    wl = np.linspace(400.0, 1000.0, BANDS)
    hdr, raw = write_envi(tmp_path / "cube", cube, wl, extra={"plantfuse capture": "cap-19"})
    img = spectral.envi.open(str(hdr), str(raw))
    assert (img.nrows, img.ncols, img.nbands) == (48, 782, BANDS)
    assert img.metadata["interleave"] == "bil" and img.bands.band_unit == "Nanometers"
    np.testing.assert_allclose(img.bands.centers, wl, atol=5e-5)
    for r, c in [(0, 0), (7, 300), (47, 781), (20, 555)]:
        np.testing.assert_array_equal(np.asarray(img.read_pixel(r, c)), cube[r, c])
    np.testing.assert_array_equal(np.asarray(img.read_band(321)), cube[:, :, 321])


GDALINFO = shutil.which("gdalinfo")


@pytest.mark.skipif(
    GDALINFO is None,
    reason="gdalinfo is not installed (Debian package gdal-bin; scripts/setup.sh installs it)",
)
def test_582_band_envi_cube_reads_in_gdal(tmp_path) -> None:
    """GDAL's command line (what QGIS and rasterio read with) opens the cube through its ENVI
    driver: size, band count, data type, each band's wavelength, and the values of a few pixels."""
    rng = np.random.default_rng(6)
    cube = rng.integers(0, 4096, (24, 782, BANDS)).astype(np.uint16)
    wl = np.linspace(400.0, 1000.0, BANDS)
    _, raw = write_envi(tmp_path / "cube", cube, wl)
    proc = subprocess.run(
        [GDALINFO, "-json", str(raw)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert info["driverShortName"] == "ENVI" and info["size"] == [782, 24]
    assert len(info["bands"]) == BANDS and {b["type"] for b in info["bands"]} == {"UInt16"}
    got = [float(b["description"].split()[0]) for b in info["bands"]]
    np.testing.assert_allclose(got, wl, atol=5e-4)
    for r, c, b in [(0, 0, 0), (7, 300, 321), (23, 781, BANDS - 1)]:
        loc = subprocess.run(
            ["gdallocationinfo", "-valonly", "-b", str(b + 1), str(raw), str(c), str(r)],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert loc.returncode == 0 and int(loc.stdout.strip()) == cube[r, c, b], loc.stderr
