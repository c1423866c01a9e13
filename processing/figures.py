"""Figures a scientist reads without asking (pure functions: arrays in, a PNG file out).

Conventions, after Matplotlib's and PlantCV's: a picture of the plant is in millimetres with
equal aspect and a scale bar; every colour map has a colour bar naming the quantity and unit;
a colour composite names its bands and uses one stretch for all three channels (a per-channel
stretch changes the colours: green leaves turn grey-white); a spectrum is the median with its
interquartile band, and says how many points and which mask; a legend only when there is more
than one series.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .cloud import SpectralCloud

TRUE_COLOUR_NM = (640.0, 550.0, 460.0)  # red, green, blue
MAX_BAND_OFFSET_NM = 25.0  # a "true" colour band must lie this close to its target


def composite_bands(wavelengths_nm: np.ndarray) -> tuple[list[int], list[float], bool]:
    """Band indices for a colour composite, their wavelengths, and whether it is true colour.

    True colour: the bands nearest 640/550/460 nm, when each is within ``MAX_BAND_OFFSET_NM``.
    Otherwise (a 650-950 nm camera) a false-colour composite of the longest, middle and
    shortest band, named so."""
    w = np.asarray(wavelengths_nm, float)
    idx = [int(np.argmin(np.abs(w - t))) for t in TRUE_COLOUR_NM]
    if all(abs(w[i] - t) <= MAX_BAND_OFFSET_NM for i, t in zip(idx, TRUE_COLOUR_NM)):
        return idx, [float(w[i]) for i in idx], True
    order = np.argsort(w)
    idx = [int(order[-1]), int(order[len(order) // 2]), int(order[0])]
    return idx, [float(w[i]) for i in idx], False


def composite(spectra: np.ndarray, wavelengths_nm: np.ndarray, offset: float = 0.0,
              percentile: float = 99.0, gamma: float = 2.2) -> tuple[np.ndarray, list[float], bool]:
    """(N, 3) float RGB in [0, 1] from spectra (N, B): one linear stretch, the same for all three
    channels (0 at ``offset``, 1 at the ``percentile`` of all three together), then the display's
    gamma (the stretch is linear in the signal; a screen is not), the same for every channel."""
    idx, nm, true = composite_bands(wavelengths_nm)
    rgb = np.asarray(spectra, float)[:, idx] - offset
    finite = rgb[np.isfinite(rgb)]
    hi = float(np.percentile(finite, percentile)) if finite.size else 1.0
    rgb = np.clip(np.nan_to_num(rgb, nan=0.0) / (hi if hi > 0 else 1.0), 0.0, 1.0) ** (1.0 / gamma)
    return rgb, nm, true


def _top_raster(points_mm: np.ndarray, values: np.ndarray, cell_mm: float, keep: str = "top"
                ) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """Orthographic top view (station X across, Y along): per cell the value of the highest point."""
    x, y, z = points_mm[:, 0], points_mm[:, 1], points_mm[:, 2]
    x0, y0 = float(np.min(x)), float(np.min(y))
    nx = int(np.ceil((np.max(x) - x0) / cell_mm)) + 1
    ny = int(np.ceil((np.max(y) - y0) / cell_mm)) + 1
    ix = ((x - x0) / cell_mm).astype(int)
    iy = ((y - y0) / cell_mm).astype(int)
    vals = np.asarray(values, float)
    shape = (ny, nx) + vals.shape[1:]
    out = np.full(shape, np.nan)
    order = np.argsort(z)  # painter's algorithm: the highest point of a cell is drawn last
    out[iy[order], ix[order]] = vals[order]
    extent = (x0, x0 + nx * cell_mm, y0 + ny * cell_mm, y0)  # imshow: left, right, bottom, top
    return out, extent


def _scale_bar(ax, extent: tuple[float, float, float, float]) -> None:
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    width = abs(extent[1] - extent[0])
    nice = [1, 2, 5, 10, 20, 50, 100, 200, 500]
    length = max([n for n in nice if n <= width / 4] or [1])
    ax.add_artist(AnchoredSizeBar(ax.transData, length, f"{length} mm", "lower right", pad=0.4, color="white",
                                  frameon=False, size_vertical=max(width / 150, 0.5)))


def _save(fig, path: Path) -> Path:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, format="png")
    os.replace(tmp, path)
    return path


def plant_figure(path: str | Path, cloud: SpectralCloud, ndvi_values: np.ndarray, *, depth_mm: np.ndarray | None = None,
                 offset: float = 0.0, cell_mm: float | None = None, title: str = "") -> Path:
    """Three panels of the fused cloud seen from above, in station millimetres with equal aspect
    and a scale bar: the colour composite (bands named, one stretch), the height above the
    platform (colour bar in mm; from the raw depth frame's distance when the cloud has no
    station frame) and NDVI (colour bar)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    pts = np.asarray(cloud.points_mm, float)
    ok = np.all(np.isfinite(pts), 1)
    pts, spectra, vi = pts[ok], np.asarray(cloud.spectra)[ok], np.asarray(ndvi_values, float)[ok]
    fig = Figure(figsize=(15, 5.4), dpi=100, layout="constrained")
    axes = fig.subplots(1, 3, sharex=True, sharey=True)
    if len(pts) == 0:
        for ax in axes:
            ax.text(0.5, 0.5, "no points", ha="center", transform=ax.transAxes)
        return _save(fig, Path(path))
    if cell_mm is None:  # about the points' own spacing
        span = max(np.ptp(pts[:, 0]), np.ptp(pts[:, 1]), 1.0)
        cell_mm = max(span / np.sqrt(len(pts)) * 1.2, 0.25)
    station = (cloud.frame or "station") == "station"
    rgb, nm, true = composite(spectra, cloud.wavelengths_nm, offset=offset)
    img, ext = _top_raster(pts, rgb, cell_mm)
    img = np.where(np.isnan(img), 0.15, img)  # no point: dark grey
    axes[0].imshow(img, extent=ext, interpolation="nearest")
    kind = "true colour" if true else "false colour"
    q = "reflectance" if cloud.quantity == "reflectance" else "DN"
    axes[0].set_title(f"{kind} ({q}, one stretch)\nR {nm[0]:.0f} nm, G {nm[1]:.0f} nm, B {nm[2]:.0f} nm")
    z = pts[:, 2]
    zimg, _ = _top_raster(pts, z, cell_mm)
    im = axes[1].imshow(zimg, extent=ext, interpolation="nearest", cmap="viridis")
    fig.colorbar(im, ax=axes[1], label="height above the platform (mm)" if station else "z, depth frame (mm)",
                 shrink=0.85)
    axes[1].set_title("height\n(highest point per cell)")
    vimg, _ = _top_raster(pts, vi, cell_mm)
    im = axes[2].imshow(vimg, extent=ext, interpolation="nearest", cmap="RdYlGn", vmin=-0.2, vmax=1.0)
    fig.colorbar(im, ax=axes[2], label="NDVI (R800, R670)", shrink=0.85)
    axes[2].set_title("NDVI\n(each point's spectrum)")
    for ax in axes:
        ax.set_aspect("equal")
        ax.set_facecolor("0.15")
        ax.set_xlabel("x (mm)" + ("" if station else ", depth frame"))
        _scale_bar(ax, ext)
    axes[0].set_ylabel("y (mm), along the stage travel" if station else "y (mm), depth frame")
    if title:
        fig.suptitle(title)
    return _save(fig, Path(path))


def depth_figure(path: str | Path, depth_mm: np.ndarray, title: str = "depth frame") -> Path:
    """A depth frame with its colour bar in mm (pixel axes: the sensor's own image)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    z = np.asarray(depth_mm, float)
    fig = Figure(figsize=(6, 4.8), dpi=100, layout="constrained")
    ax = fig.subplots()
    finite = z[np.isfinite(z) & (z > 0)]
    lo, hi = (np.percentile(finite, (1, 99)) if finite.size else (0, 1))
    im = ax.imshow(np.where(z > 0, z, np.nan), cmap="turbo_r", vmin=lo, vmax=hi, interpolation="nearest")
    fig.colorbar(im, ax=ax, label="distance from the sensor (mm)")
    ax.set(title=title, xlabel="column (px)", ylabel="row (px)")
    return _save(fig, Path(path))


def spectra_panel(ax, wavelengths_nm: np.ndarray, series: dict[str, np.ndarray], ylabel: str, mask: str,
                  centres: dict[str, np.ndarray] | None = None) -> None:
    """Median (or the given ``centres``, e.g. the traits' mean spectra) and interquartile band of
    each series of spectra (n, B); the title says which, n and the mask, a legend only when there
    is more than one series."""
    w = np.asarray(wavelengths_nm, float)
    ns = []
    for k, (name, s) in enumerate(series.items()):
        s = np.asarray(s, float)
        ns.append(len(s))
        if len(s) == 0:
            continue
        q1, med, q3 = np.nanpercentile(s, (25, 50, 75), axis=0)
        line = med if centres is None else np.asarray(centres[name], float)
        c = f"C{k}"
        ax.fill_between(w, q1, q3, color=c, alpha=0.25, linewidth=0)
        ax.plot(w, line, color=c, lw=1.3, label=f"{name} (n = {len(s)})")
    if len(series) > 1:
        ax.legend(fontsize=8)
    n_txt = f"n = {ns[0]} points" if len(ns) == 1 else f"n = {', '.join(str(n) for n in ns)} points"
    what = "median" if centres is None else "mean (as in traits.csv)"
    ax.set_title(f"{what} and interquartile range; {n_txt}\nmask: {mask}", fontsize=9)
    ax.set(xlabel="wavelength (nm)", ylabel=ylabel)


def correction_figure(path: str | Path, wavelengths_nm: np.ndarray, before: list[np.ndarray], after: list[np.ndarray],
                      view_names: list[str] | None = None) -> Path:
    """Before (signal rate) and after (reflectance) the light-field correction, per view; a
    one-view station has no "view 0" label."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    names = view_names or ([f"view {k}" for k in range(len(before))] if len(before) > 1 else ["plant"])
    fig = Figure(figsize=(11, 4.0), dpi=95, layout="constrained")
    ax = fig.subplots(1, 2)
    spectra_panel(ax[0], wavelengths_nm, dict(zip(names, before)), "signal rate (DN/ms above dark)",
                  "plant points (NDVI mask)")
    spectra_panel(ax[1], wavelengths_nm, dict(zip(names, after)), "reflectance (1)",
                  "plant points without correction flags")
    ax[1].set_ylim(0, 1)
    fig.suptitle("light-field reflectance correction")
    return _save(fig, Path(path))


def leaf_spectra_figure(path: str | Path, cloud: SpectralCloud, labels: np.ndarray, title: str = "") -> Path:
    """Each leaf's spectrum as the traits give it (the mean over the leaf's points without
    correction flags, :func:`processing.leaf_spectra.leaf_spectrum`) with the interquartile range
    of the same points."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from .leaf_spectra import clean_points, leaf_spectrum

    labels = np.asarray(labels)
    ids = [int(i) for i in np.unique(labels) if i >= 0]
    clean = clean_points(cloud)
    flags = cloud.reflectance_flags
    mask = ("points of each labelled leaf (traits stage)"
            + (" without correction flags" if flags is not None else ""))
    spectra = np.asarray(cloud.spectra)
    series: dict[str, np.ndarray] = {}
    centres: dict[str, np.ndarray] = {}
    for i in ids:
        spec = leaf_spectrum(cloud, labels == i, clean)
        series[f"leaf {i}"] = spectra[spec.points]
        centres[f"leaf {i}"] = spec.mean
    fig = Figure(figsize=(7, 4.2), dpi=95, layout="constrained")
    ax = fig.subplots()
    q = "reflectance (1)" if cloud.quantity == "reflectance" else "DN"
    if series:
        spectra_panel(ax, cloud.wavelengths_nm, series, q, mask, centres)
    else:
        spectra_panel(ax, cloud.wavelengths_nm, {"plant": np.zeros((0, len(cloud.wavelengths_nm)))}, q, mask)
    if title:
        fig.suptitle(title)
    return _save(fig, Path(path))
