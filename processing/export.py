"""Exports of the fused products: PLY cloud with spectra, ENVI cube, quick look, Foxglove (the
trait tables: :mod:`processing.trait_products`).

These write files (the one exception to processing/ being pure): each takes a path and writes
it atomically (a ``.tmp`` file renamed into place), streaming what is large. The byte layouts
are built by pure functions (:func:`ply_header`, :func:`envi_header`, :func:`cloud_vertex_array`,
:func:`pointcloud_message`) that the tests check on their own.

* PLY (binary little-endian): ``x y z`` float32, ``nx ny nz`` when the cloud has normals,
  ``red green blue`` uchar (:func:`cloud_rgb`: the cloud's own colour, else pseudo-RGB from the
  bands nearest 640/550/460 nm), then per-point scalars (``scalar_ndvi``, ``scalar_leaf_id``, ...)
  and one float32 property per band, ``scalar_band_000`` .... Every property past the colours
  carries CloudCompare's ``scalar_`` prefix: its PLY reader loads only XYZ, colours, normals and
  ``scalar_*`` properties, as scalar fields named without the prefix (``ndvi``, ``band_000``);
  :func:`ply_band_properties` and :func:`ply_scalar_properties` find them again by band and by
  name (and read files of the former, unprefixed naming). The wavelengths are in short header comments,
  ``comment wavelengths_nm 000 400.000 401.031 ...`` (the first band's index, then up to
  :data:`PLY_WAVELENGTHS_PER_COMMENT` values; RPly, the parser of Open3D and CloudCompare,
  aborts on a header line over ~1,024 characters), and in a sidecar JSON beside the PLY
  (:func:`ply_sidecar_path`, ``cloud.bands.json``) for tools that drop comments. See
  ``docs/products.md``. Open3D reads the positions, normals and colours (the tensor API every
  band as a point attribute); CloudCompare and plyfile also get every band as a scalar field.
* ENVI: ``.hdr`` (samples = pixels per line, lines, bands, ``data type``, ``interleave``,
  ``byte order = 0``, ``wavelength = {...}``) and the raw file, written line block by line block
  from the (memmap) cube; BIL by default, the pushbroom's own order (a line of all bands).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from .cloud import SpectralCloud

RGB_NM = (640.0, 550.0, 460.0)
PLY_SCALAR_PREFIX = (
    "scalar_"  # CloudCompare loads a PLY property as a scalar field only with this prefix
)
PLY_GEOMETRY = ("x", "y", "z", "nx", "ny", "nz", "red", "green", "blue", "alpha")
PLY_WAVELENGTHS_PER_COMMENT = 16  # ~150 characters a comment line: far under RPly's ~1,024
PLY_MAX_HEADER_LINE = 1000
ENVI_DTYPES: dict[np.dtype, int] = {
    np.dtype("uint8"): 1,
    np.dtype("int16"): 2,
    np.dtype("int32"): 3,
    np.dtype("float32"): 4,
    np.dtype("float64"): 5,
    np.dtype("uint16"): 12,
    np.dtype("uint32"): 13,
    np.dtype("int64"): 14,
    np.dtype("uint64"): 15,
}
ENVI_CODES: dict[int, np.dtype] = {v: k for k, v in ENVI_DTYPES.items()}


class ExportError(ValueError):
    pass


def _atomic(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    return path.with_name(path.name + ".tmp")


# ------------------------------------------------------------------------------ colours
def spectra_rgb(
    spectra: np.ndarray, wavelengths_nm: np.ndarray, percentiles: tuple[float, float] = (1.0, 99.0)
) -> np.ndarray:
    """uint8 (N, 3) pseudo-RGB of per-point spectra (bands nearest 640/550/460 nm, each
    stretched between its percentiles)."""
    wl = np.asarray(wavelengths_nm, float)
    idx = [int(np.argmin(np.abs(wl - t))) for t in RGB_NM]
    rgb = np.asarray(spectra, np.float32)[:, idx]
    out = np.zeros(rgb.shape, np.uint8)
    if len(rgb) == 0:
        return out
    for c in range(3):
        lo, hi = np.percentile(rgb[:, c], percentiles)
        if hi > lo:
            out[:, c] = np.clip(np.rint((rgb[:, c] - lo) * (255.0 / (hi - lo))), 0, 255)
    return out


def cloud_rgb(cloud: SpectralCloud) -> np.ndarray:
    """uint8 (N, 3) display colour of a cloud, the one every export uses (PLY and the products
    MCAP show the same colours): ``cloud.rgb`` when a stage set it, else the pseudo-RGB of the
    spectra, with points whose spectrum is not finite (flagged reflectance) grey."""
    if cloud.rgb is not None:
        rgb = np.asarray(cloud.rgb)
        if rgb.shape != (len(cloud), 3):
            raise ExportError(f"cloud rgb has shape {rgb.shape}, expected ({len(cloud)}, 3)")
        return rgb.astype(np.uint8, copy=False)
    spec = np.asarray(cloud.spectra, np.float32)
    finite = np.all(np.isfinite(spec), 1)
    if finite.all():
        return spectra_rgb(spec, cloud.wavelengths_nm)
    out = np.full((len(cloud), 3), 128, np.uint8)
    if finite.any():
        out[finite] = spectra_rgb(spec[finite], cloud.wavelengths_nm)
    return out


def scalar_rgb(
    values: np.ndarray, lo: float = -0.2, hi: float = 0.9, cmap: str = "RdYlGn"
) -> np.ndarray:
    import matplotlib

    t = np.clip((np.asarray(values, float) - lo) / (hi - lo), 0, 1)
    return (matplotlib.colormaps[cmap](t)[:, :3] * 255 + 0.5).astype(np.uint8)


# ------------------------------------------------------------------------------ PLY
def _ply_type(dt: np.dtype) -> str:
    return {
        "f4": "float",
        "f8": "double",
        "u1": "uchar",
        "i1": "char",
        "u2": "ushort",
        "i2": "short",
        "u4": "uint",
        "i4": "int",
    }[dt.str.lstrip("<>|=")]


def band_property(k: int) -> str:
    """The PLY property of band ``k`` (``scalar_band_000``; CloudCompare's scalar field ``band_000``)."""
    return f"{PLY_SCALAR_PREFIX}band_{k:03d}"


def scalar_property(name: str) -> str:
    """The PLY property of a per-point scalar (``ndvi`` -> ``scalar_ndvi``)."""
    return PLY_SCALAR_PREFIX + name


def _band_index(prop: str) -> int | None:
    name = prop[len(PLY_SCALAR_PREFIX) :] if prop.startswith(PLY_SCALAR_PREFIX) else prop
    if name.startswith("band_") and name[5:].isdigit():
        return int(name[5:])
    return None


def ply_band_properties(names: Iterable[str]) -> list[str]:
    """The band properties of a PLY's vertex element in band order (``scalar_band_NNN``, or the
    unprefixed ``band_NNN`` of older files)."""
    found = {k: n for n in names if (k := _band_index(n)) is not None}
    missing = [k for k in range(len(found)) if k not in found]
    if missing:
        raise ExportError(
            f"PLY band properties are not numbered 0..{len(found) - 1}: band(s) {missing[:5]} missing"
        )
    return [found[k] for k in range(len(found))]


def ply_scalar_properties(names: Iterable[str]) -> dict[str, str]:
    """Per-point scalars of a PLY's vertex element by name (``ndvi`` -> ``scalar_ndvi``; an
    unprefixed property of an older file by its own name), neither geometry nor band."""
    out = {}
    for n in names:
        if n in PLY_GEOMETRY or _band_index(n) is not None:
            continue
        out[n[len(PLY_SCALAR_PREFIX) :] if n.startswith(PLY_SCALAR_PREFIX) else n] = n
    return out


def cloud_vertex_dtype(cloud: SpectralCloud, scalars: dict[str, np.ndarray]) -> np.dtype:
    fields: list[tuple[str, str]] = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if cloud.normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    for name, arr in scalars.items():
        a = np.asarray(arr)
        fields.append((scalar_property(name), "<i4" if a.dtype.kind in "iub" else "<f4"))
    fields += [(band_property(k), "<f4") for k in range(cloud.spectra.shape[1])]
    return np.dtype(fields)


def ply_wavelength_comments(wavelengths_nm: np.ndarray) -> list[str]:
    """The wavelengths as short comments: ``wavelengths_nm <first band index> <nm> <nm> ...``."""
    wl = np.asarray(wavelengths_nm, float)
    n = PLY_WAVELENGTHS_PER_COMMENT
    return [
        f"wavelengths_nm {a:03d} " + " ".join(f"{w:.3f}" for w in wl[a : a + n])
        for a in range(0, len(wl), n)
    ]


def parse_ply_wavelengths(comments: Iterable[str], bands: int | None = None) -> np.ndarray:
    """The wavelengths from a PLY's comments (without the ``comment`` keyword, as plyfile gives
    them), written by :func:`ply_wavelength_comments`; ``bands``: the count to expect."""
    found: dict[int, float] = {}
    for c in comments:
        parts = c.split()
        if len(parts) < 3 or parts[0] != "wavelengths_nm":
            continue
        try:
            first = int(parts[1])
            values = [float(x) for x in parts[2:]]
        except ValueError:
            raise ExportError(
                f"PLY comment {c[:60]!r}...: not 'wavelengths_nm <band> <nm> ...'"
            ) from None
        for k, w in enumerate(values):
            found[first + k] = w
    n = bands if bands is not None else len(found)
    missing = [k for k in range(n) if k not in found]
    if missing:
        raise ExportError(
            f"PLY comments give no wavelength for band(s) {missing[:5]}{'...' if len(missing) > 5 else ''}"
        )
    return np.array([found[k] for k in range(n)])


def ply_header(
    cloud: SpectralCloud, dtype: np.dtype, comments: Iterable[str] = (), faces: int | None = None
) -> bytes:
    """The PLY header of ``cloud``'s vertices (``dtype``); with ``faces``, a triangle mesh: a
    ``face`` element of that many ``vertex_indices`` lists (uchar count, int indices) after them."""
    what = "spectral cloud" if faces is None else "spectral mesh"
    lines = [
        "ply",
        "format binary_little_endian 1.0",
        f"comment plantfuse-station {what}: frame {cloud.frame or '?'}, "
        f"quantity {cloud.quantity}, view {cloud.view_id}",
        f"comment bands {cloud.spectra.shape[1]}: properties {band_property(0)} ..., wavelengths below and in "
        "the sidecar .bands.json; scalar_ prefix: CloudCompare scalar fields",
    ]
    lines += [f"comment {c}" for c in ply_wavelength_comments(cloud.wavelengths_nm)]
    lines += [f"comment {c}" for c in comments]
    lines.append(f"element vertex {len(cloud)}")
    fields: dict[str, Any] = dict(dtype.fields or {})
    lines += [f"property {_ply_type(fields[n][0])} {n}" for n in dtype.names or ()]
    if faces is not None:
        lines += [f"element face {faces}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    long = [ln[:40] for ln in lines if len(ln) > PLY_MAX_HEADER_LINE]
    if long:
        raise ExportError(
            f"PLY header line(s) over {PLY_MAX_HEADER_LINE} characters (RPly aborts): {long}"
        )
    return ("\n".join(lines) + "\n").encode("ascii")


def ply_sidecar_path(ply_path: str | Path) -> Path:
    """``cloud.ply`` -> ``cloud.bands.json``: the bands of a PLY for tools that drop comments."""
    p = Path(ply_path)
    return p.with_name(p.stem + ".bands.json")


def ply_sidecar(
    cloud: SpectralCloud, ply_name: str, dtype: np.dtype, faces: int | None = None
) -> dict[str, Any]:
    wl = np.asarray(cloud.wavelengths_nm, float)
    return {
        "ply": ply_name,
        "points": len(cloud),
        **({} if faces is None else {"faces": faces}),
        "quantity": cloud.quantity,
        "unit": "reflectance (0-1)" if cloud.quantity == "reflectance" else "DN",
        "frame": cloud.frame,
        "position_unit": "mm",
        "properties": list(dtype.names or ()),
        "normals": cloud.normals is not None,
        "bands": [
            {"property": band_property(k), "wavelength_nm": float(w)} for k, w in enumerate(wl)
        ],
        "scalars": ply_scalar_properties(dtype.names or ()),
        "wavelength_units": "Nanometers",
    }


def cloud_vertex_array(
    cloud: SpectralCloud, scalars: dict[str, np.ndarray], sl: slice, rgb: np.ndarray
) -> np.ndarray:
    dt = cloud_vertex_dtype(cloud, scalars)
    pts = cloud.points_mm[sl]
    out = np.empty(len(pts), dt)
    out["x"], out["y"], out["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if cloud.normals is not None:
        n = cloud.normals[sl]
        out["nx"], out["ny"], out["nz"] = n[:, 0], n[:, 1], n[:, 2]
    out["red"], out["green"], out["blue"] = rgb[sl, 0], rgb[sl, 1], rgb[sl, 2]
    for name, arr in scalars.items():
        out[scalar_property(name)] = np.asarray(arr)[sl]
    spec = cloud.spectra[sl]
    for k in range(spec.shape[1]):
        out[band_property(k)] = spec[:, k]
    return out


def write_ply(
    path: str | Path,
    cloud: SpectralCloud,
    scalars: dict[str, np.ndarray] | None = None,
    rgb: np.ndarray | None = None,
    chunk: int = 32768,
    faces: np.ndarray | None = None,
) -> Path:
    """Binary little-endian PLY of the cloud with every band as a vertex property, and its
    sidecar :func:`ply_sidecar_path`. ``rgb`` overrides :func:`cloud_rgb` (the cloud's colour).
    ``faces`` (F, 3) vertex indices make it a triangle mesh (a ``face`` element after the
    vertices, as Open3D's and CloudCompare's PLY readers take a mesh)."""
    path = Path(path)
    scalars = dict(scalars or {})
    for name, arr in scalars.items():
        if len(arr) != len(cloud):
            raise ExportError(f"PLY scalar {name!r} has {len(arr)} values for {len(cloud)} points")
        if not name.isidentifier() or name in PLY_GEOMETRY or _band_index(name) is not None:
            raise ExportError(f"PLY scalar name {name!r} is not usable")
    rgb = cloud_rgb(cloud) if rgb is None else np.asarray(rgb, np.uint8)
    dt = cloud_vertex_dtype(cloud, scalars)
    tri = None if faces is None else _face_records(faces, len(cloud))
    n_faces = None if tri is None else len(tri)
    tmp = _atomic(path)
    with open(tmp, "wb") as f:
        f.write(ply_header(cloud, dt, faces=n_faces))
        for a in range(0, len(cloud), chunk):
            f.write(cloud_vertex_array(cloud, scalars, slice(a, a + chunk), rgb).tobytes())
        if tri is not None:
            f.write(tri.tobytes())
    side = ply_sidecar_path(path)
    stmp = _atomic(side)
    stmp.write_text(json.dumps(ply_sidecar(cloud, path.name, dt, n_faces), indent=1) + "\n")
    os.replace(stmp, side)
    os.replace(tmp, path)
    return path


def _face_records(faces: np.ndarray, vertices: int) -> np.ndarray:
    """The PLY ``face`` records (uchar 3, three int32 indices) of triangles ``faces`` (F, 3)."""
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ExportError(f"PLY faces have shape {f.shape}, expected (F, 3)")
    if len(f) and (f.min() < 0 or f.max() >= vertices):
        raise ExportError(
            f"PLY face indices span {int(f.min())}..{int(f.max())}, outside 0..{vertices - 1}"
        )
    out = np.empty(len(f), np.dtype([("n", "u1"), ("v", "<i4", (3,))]))
    out["n"] = 3
    out["v"] = f
    return out


# ------------------------------------------------------------------------------ ENVI
def envi_header(
    shape: tuple[int, int, int],
    dtype: np.dtype,
    wavelengths_nm: np.ndarray | None,
    interleave: str = "bil",
    description: str = "",
    extra: dict[str, Any] | None = None,
) -> str:
    lines_, samples, bands = shape
    dtype = np.dtype(dtype)
    if dtype.newbyteorder("<") not in ENVI_DTYPES:
        raise ExportError(f"ENVI has no data type for {dtype}")
    rows = [
        "ENVI",
        f"description = {{{description}}}",
        f"samples = {samples}",
        f"lines = {lines_}",
        f"bands = {bands}",
        "header offset = 0",
        "file type = ENVI Standard",
        f"data type = {ENVI_DTYPES[dtype.newbyteorder('<')]}",
        f"interleave = {interleave}",
        f"byte order = {0 if dtype.byteorder in '<|=' else 1}",
    ]
    if wavelengths_nm is not None:
        rows.append("wavelength units = Nanometers")
        rows.append(
            "wavelength = {"
            + ", ".join(f"{w:.4f}" for w in np.asarray(wavelengths_nm, float))
            + "}"
        )
    for k, v in (extra or {}).items():
        rows.append(f"{k} = {v}")
    return "\n".join(rows) + "\n"


def write_envi(
    base: str | Path,
    cube: np.ndarray,
    wavelengths_nm: np.ndarray | None,
    interleave: str = "bil",
    block_lines: int = 64,
    description: str = "plantfuse-station pushbroom cube",
    extra: dict[str, Any] | None = None,
) -> tuple[Path, Path]:
    """``base.hdr`` + ``base.raw`` from a (lines, pixels, bands) cube, streamed in line blocks."""
    if cube.ndim != 3:
        raise ExportError(f"cube must be (lines, pixels, bands); got shape {cube.shape}")
    if interleave not in ("bil", "bip", "bsq"):
        raise ExportError(f"interleave must be bil, bip or bsq; got {interleave!r}")
    if wavelengths_nm is not None and len(wavelengths_nm) != cube.shape[2]:
        raise ExportError(f"{len(wavelengths_nm)} wavelengths for {cube.shape[2]} bands")
    base = Path(base)
    hdr, raw = base.with_suffix(".hdr"), base.with_suffix(".raw")
    dt = cube.dtype.newbyteorder("<")
    tmp = _atomic(raw)
    lines = cube.shape[0]
    with open(tmp, "wb") as f:
        if interleave == "bsq":
            for b in range(cube.shape[2]):  # one band plane at a time, still in line blocks
                for a in range(0, lines, block_lines):
                    f.write(
                        np.ascontiguousarray(cube[a : a + block_lines, :, b], dtype=dt).tobytes()
                    )
        else:
            from .fusion import release_memmap_pages

            for a in range(0, lines, block_lines):
                block = np.asarray(cube[a : a + block_lines], dtype=dt)
                if interleave == "bil":
                    block = block.transpose(0, 2, 1)
                f.write(np.ascontiguousarray(block).tobytes())
                del block
                release_memmap_pages(
                    cube, a, min(a + block_lines, lines)
                )  # keep a memmap's pages out of RSS
    os.replace(tmp, raw)
    htmp = _atomic(hdr)
    htmp.write_text(envi_header(cube.shape, dt, wavelengths_nm, interleave, description, extra))
    os.replace(htmp, hdr)
    return hdr, raw


def read_envi_header(path: str | Path) -> dict[str, str]:
    text = Path(path).read_text()
    if not text.startswith("ENVI"):
        raise ExportError(f"{path}: not an ENVI header (does not start with 'ENVI')")
    out: dict[str, str] = {}
    key, buf = None, ""
    for line in text.splitlines()[1:]:
        if key is not None:  # inside {...}
            buf += " " + line.strip()
            if "}" in line:
                out[key] = buf.strip()
                key = None
            continue
        if "=" not in line:
            continue
        k, v = (s.strip() for s in line.split("=", 1))
        if v.startswith("{") and "}" not in v:
            key, buf = k.lower(), v
        else:
            out[k.lower()] = v
    return out


def read_envi(hdr_path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Memmap of an ENVI file as (lines, pixels, bands), and its wavelengths (our own reader)."""
    h = read_envi_header(hdr_path)
    try:
        lines, samples, bands = int(h["lines"]), int(h["samples"]), int(h["bands"])
        dt = ENVI_CODES[int(h["data type"])].newbyteorder(
            ">" if int(h.get("byte order", "0")) else "<"
        )
        inter = h.get("interleave", "bsq").lower()
        offset = int(h.get("header offset", "0"))
    except (KeyError, ValueError) as e:
        raise ExportError(f"{hdr_path}: header field missing or malformed: {e}") from None
    raw = Path(hdr_path).with_suffix(".raw")
    shape = {
        "bil": (lines, bands, samples),
        "bip": (lines, samples, bands),
        "bsq": (bands, lines, samples),
    }[inter]
    mm = np.memmap(raw, dtype=dt, mode="r", offset=offset, shape=shape)
    cube = {
        "bil": lambda a: a.transpose(0, 2, 1),
        "bip": lambda a: a,
        "bsq": lambda a: a.transpose(1, 2, 0),
    }[inter](mm)
    wl = None
    if "wavelength" in h:
        wl = np.array([float(x) for x in h["wavelength"].strip("{} ").split(",") if x.strip()])
    return cube, wl


# ------------------------------------------------------------------------------ quick look
def oblique_view(
    points: np.ndarray, elevation_deg: float = 50.0, azimuth_deg: float = -60.0
) -> tuple[np.ndarray, np.ndarray]:
    """Orthographic view from above at an angle: 2-D image coordinates (N, 2) and depth (N,)
    along the view (larger is nearer the viewer)."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    right = np.array([np.cos(az), np.sin(az), 0.0])
    toward = np.array(
        [-np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)]
    )  # toward the viewer
    up = np.cross(toward, right)
    c = points - points.mean(0)
    return np.stack([c @ right, c @ up], 1), c @ toward


def _pseudo_rgb(cube: np.ndarray, wavelengths_nm: np.ndarray) -> np.ndarray:
    try:
        from .preview import pseudo_rgb
    except ImportError:  # processing.preview (daemon's branch) not merged yet: a minimal stand-in
        idx = [int(np.argmin(np.abs(np.asarray(wavelengths_nm) - t))) for t in RGB_NM]
        rgb = np.concatenate(
            [np.asarray(cube[a : a + 128])[:, :, idx] for a in range(0, cube.shape[0], 128)]
        )
        return spectra_rgb(rgb.reshape(-1, 3), np.asarray(RGB_NM)).reshape(rgb.shape)
    return pseudo_rgb(cube, wavelengths_nm)


def _colorize_depth(depth_mm: np.ndarray) -> np.ndarray:
    try:
        from .preview import colorize_depth
    except ImportError:
        z = np.asarray(depth_mm, float)
        ok = np.isfinite(z)
        out = np.zeros(z.shape + (3,), np.uint8)
        if ok.any():
            lo, hi = np.percentile(z[ok], (1, 99))
            out[ok] = scalar_rgb(-z[ok], -hi, -lo, "turbo")
        return out
    return colorize_depth(depth_mm)


def write_quicklook(
    path: str | Path,
    cube: np.ndarray | None,
    wavelengths_nm: np.ndarray | None,
    depth_mm: np.ndarray | None,
    cloud: SpectralCloud | None,
    ndvi_values: np.ndarray | None,
    title: str = "",
) -> Path:
    """PNG: pseudo-RGB of the cube, the depth image, and the fused cloud seen obliquely from
    above, coloured by NDVI (painter's algorithm: points drawn far to near)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(15, 5.2), dpi=110)
    axes = fig.subplots(1, 3)
    if cube is not None and wavelengths_nm is not None:
        axes[0].imshow(_pseudo_rgb(cube, wavelengths_nm), aspect="auto", interpolation="nearest")
        axes[0].set_title("cube, pseudo-RGB (u down, v across)")
    if depth_mm is not None:
        axes[1].imshow(_colorize_depth(depth_mm), interpolation="nearest")
        axes[1].set_title("depth")
    if cloud is not None and len(cloud):
        xy, near = oblique_view(cloud.points_mm)
        order = np.argsort(near)
        vals = ndvi_values if ndvi_values is not None else np.zeros(len(cloud))
        sc = axes[2].scatter(
            xy[order, 0],
            xy[order, 1],
            c=np.asarray(vals)[order],
            s=1.5,
            cmap="RdYlGn",
            vmin=-0.2,
            vmax=0.9,
            linewidths=0,
        )
        axes[2].set_aspect("equal")
        axes[2].set_facecolor("0.25")
        fig.colorbar(sc, ax=axes[2], label="NDVI")
        axes[2].set_title(f"fused cloud ({len(cloud)} points), NDVI")
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title)
    path = Path(path)
    tmp = _atomic(path)
    fig.savefig(tmp, format="png")
    os.replace(tmp, path)
    return path


# ------------------------------------------------------------------------------ Foxglove
def pointcloud_message(
    cloud: SpectralCloud,
    timestamp_ns: int,
    frame_id: str = "station",
    scalars: dict[str, np.ndarray] | None = None,
    rgb: np.ndarray | None = None,
    bands: Iterable[int] = (),
):
    """A ``foxglove.PointCloud`` protobuf of the cloud: x, y, z float32 in metres (Foxglove's
    unit: the station's millimetres / 1000) in ``frame_id``, packed colour
    ``red green blue alpha`` (uint8), the given scalars (float32) and any chosen bands."""
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.Pose_pb2 import Pose as FgPose

    scalars = dict(scalars or {})
    bands = list(bands)
    rgb = cloud_rgb(cloud) if rgb is None else np.asarray(rgb, np.uint8)
    fields = [
        ("x", "<f4", 7),
        ("y", "<f4", 7),
        ("z", "<f4", 7),
        ("red", "u1", 1),
        ("green", "u1", 1),
        ("blue", "u1", 1),
        ("alpha", "u1", 1),
    ]
    fields += [(name, "<f4", 7) for name in scalars]
    fields += [(f"band_{k:03d}", "<f4", 7) for k in bands]
    dt = np.dtype([(n, t) for n, t, _ in fields])
    arr = np.zeros(len(cloud), dt)
    p = cloud.points_mm / 1000.0
    arr["x"], arr["y"], arr["z"] = p[:, 0], p[:, 1], p[:, 2]
    arr["red"], arr["green"], arr["blue"], arr["alpha"] = rgb[:, 0], rgb[:, 1], rgb[:, 2], 255
    for name, vals in scalars.items():
        arr[name] = vals
    for k in bands:
        arr[f"band_{k:03d}"] = cloud.spectra[:, k]
    msg = PointCloud()
    msg.timestamp.FromNanoseconds(int(timestamp_ns))
    msg.frame_id = frame_id
    msg.pose.CopyFrom(FgPose())
    msg.pose.orientation.w = 1.0
    msg.point_stride = dt.itemsize
    for name, _, code in fields:
        offset = dict(dt.fields or {})[name][1]
        msg.fields.append(PackedElementField(name=name, offset=offset, type=code))  # type: ignore[arg-type]
    msg.data = arr.tobytes()
    return msg
