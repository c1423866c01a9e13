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
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .cloud import SpectralCloud

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

TRUE_COLOUR_NM = (640.0, 550.0, 460.0)  # red, green, blue
MAX_BAND_OFFSET_NM = 25.0  # a "true" colour band must lie this close to its target
ROBUST_PERCENTILES = (1.0, 99.0)  # colour ranges: a few stray points must not set the scale


@dataclass(frozen=True)
class Caption:
    """Which capture a picture shows: its id, the plant, the view (None: the whole capture) and the
    station family (``pushbroom``: one linear scan; ``snapshot``: views around a rotary holder)."""

    capture_id: str = ""
    plant_id: str = ""
    view: int | None = None
    views: int = 1
    family: str = "pushbroom"

    def line(self) -> str:
        """``capture C · plant P · view 3 of 15`` (``one scan`` on a pushbroom station, ``all 15
        views`` for a merged picture)."""
        if self.family == "pushbroom":
            where = "one scan"
        elif self.view is None:
            where = f"all {self.views} views" if self.views > 1 else "one view"
        else:
            where = f"view {self.view} of {self.views}"
        return f"capture {self.capture_id or '?'} · plant {self.plant_id or '?'} · {where}"

    def for_view(self, view: int) -> Caption:
        return Caption(self.capture_id, self.plant_id, view, self.views, self.family)


def robust_range(
    values: np.ndarray, percentiles: tuple[float, float] = ROBUST_PERCENTILES
) -> tuple[float, float]:
    """The colour range of ``values``: their 1st and 99th percentile (finite values only), widened to
    a non-empty span."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return 0.0, 1.0
    lo, hi = (float(x) for x in np.percentile(v, percentiles))
    return (lo, hi) if hi > lo else (lo - 0.5, hi + 0.5)


SUPTITLE_PT = 11.0


def _fit_lines(parts: list[str], width_chars: int, sep: str) -> list[str]:
    """``parts`` joined by ``sep`` into lines of at most ``width_chars`` (a part longer stays whole)."""
    lines: list[str] = []
    for part in parts:
        if lines and len(lines[-1]) + len(sep) + len(part) <= width_chars:
            lines[-1] += sep + part
        else:
            lines.append(part)
    return lines


def _suptitle(fig: Figure, what: str, caption: Caption | None, title: str = "") -> None:
    """On top of every picture: what it shows, and which capture, plant and view, wrapped to the
    figure's width (about 0.6 em a character)."""
    width_chars = max(20, int(fig.get_figwidth() * 72 / (0.6 * SUPTITLE_PT)))
    lines = _fit_lines([p.strip() for p in (title or what).split(";")], width_chars, "; ")
    if caption is not None:
        lines += _fit_lines(caption.line().split(" · "), width_chars, " · ")
    fig.suptitle("\n".join(lines), fontsize=SUPTITLE_PT)


def _new_figure(figsize: tuple[float, float], dpi: int = 100) -> Figure:
    """A figure without a layout engine: :func:`_place` sets its margins (a layout engine costs a
    whole extra draw per picture, ~40 % of a capture's quick-look CPU, issue 27)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, dpi=dpi)


LINE = 1.25  # a text line's height over its font size
TITLE_PAD_PT = 6.0  # matplotlib's axes.titlepad


def _lines(text: str) -> int:
    return text.count("\n") + 1 if text else 0


def _place(
    fig: Figure,
    *,
    left: float,
    right: float,
    bottom: float,
    wspace: float = 0.0,
    hspace: float = 0.0,
) -> None:
    """Margins and gaps of the figure's subplot grid, in inches (``left``: y tick labels and axis
    label; ``right``: a colour bar's ticks and label or a legend beside the last panel;
    ``wspace``/``hspace``: between panels), and a top margin that holds the suptitle's lines
    and the tallest panel title: the fixed layout that replaces matplotlib's constrained
    layout, from the text's line counts and font sizes instead of a measuring draw."""
    w_in, h_in = fig.get_size_inches()
    sup = fig.get_suptitle()
    top = 0.02 * h_in + _lines(sup) * SUPTITLE_PT * LINE / 72 + 0.12
    titled = [ax for ax in fig.axes if ax.get_title() and getattr(ax, "_colorbar", None) is None]
    if titled:
        top += (
            max(_lines(ax.get_title()) * float(ax.title.get_fontsize()) * LINE for ax in titled)
            / 72
        )
        top += TITLE_PAD_PT / 72
    specs = [ax.get_subplotspec() for ax in fig.axes]
    gs = next((sp.get_topmost_subplotspec().get_gridspec() for sp in specs if sp), None)
    rows, cols = gs.get_geometry() if gs is not None else (1, 1)
    # matplotlib's wspace and hspace are fractions of the mean panel width and height
    ax_w = max((w_in - left - right - (cols - 1) * wspace) / cols, 0.1)
    ax_h = max((h_in - top - bottom - (rows - 1) * hspace) / rows, 0.1)
    fig.subplots_adjust(
        left=left / w_in,
        right=1 - right / w_in,
        bottom=bottom / h_in,
        top=max(1 - top / h_in, bottom / h_in + 0.05),
        wspace=wspace / ax_w,
        hspace=hspace / ax_h,
    )


def _axis_labels(frame: str, family: str) -> tuple[str, str, str]:
    """x label, y label and the height colour bar's label of a top view in ``frame``: on a pushbroom
    station y runs along the stage travel; on a rotary (snapshot) station the station's y is just
    its horizontal axis; a camera frame says so."""
    if frame in ("", "station"):
        y = "y (mm), along the stage travel" if family == "pushbroom" else "y (mm), station frame"
        x = "x (mm), across the stage travel" if family == "pushbroom" else "x (mm), station frame"
        return x, y, "height above the platform (mm)"
    if frame == "holder":
        return "x (mm), holder frame", "y (mm), holder frame", "height above the holder (mm)"
    name = {"depth": "depth sensor", "camera:rgbd": "RGB-D camera"}.get(frame, frame)
    return f"x (mm), {name} frame", f"y (mm), {name} frame", f"z (mm), {name} frame (distance)"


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


def composite(
    spectra: np.ndarray,
    wavelengths_nm: np.ndarray,
    offset: float = 0.0,
    percentile: float = 99.0,
    gamma: float = 2.2,
) -> tuple[np.ndarray, list[float], bool]:
    """(N, 3) float RGB in [0, 1] from spectra (N, B): one linear stretch, the same for all three
    channels (0 at ``offset``, 1 at the ``percentile`` of all three together), then the display's
    gamma (the stretch is linear in the signal; a screen is not), the same for every channel."""
    idx, nm, true = composite_bands(wavelengths_nm)
    rgb = np.asarray(spectra, float)[:, idx] - offset
    finite = rgb[np.isfinite(rgb)]
    hi = float(np.percentile(finite, percentile)) if finite.size else 1.0
    rgb = np.clip(np.nan_to_num(rgb, nan=0.0) / (hi if hi > 0 else 1.0), 0.0, 1.0) ** (1.0 / gamma)
    return rgb, nm, true


def _top_raster(
    points_mm: np.ndarray, values: np.ndarray, cell_mm: float, keep: str = "top"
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
    ax.add_artist(
        AnchoredSizeBar(
            ax.transData,
            length,
            f"{length} mm",
            "lower right",
            pad=0.4,
            color="white",
            frameon=False,
            size_vertical=max(width / 150, 0.5),
        )
    )


def _save(fig, path: Path) -> Path:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, format="png")
    os.replace(tmp, path)
    return path


def make_plant_figure(
    cloud: SpectralCloud,
    ndvi_values: np.ndarray,
    *,
    offset: float = 0.0,
    cell_mm: float | None = None,
    title: str = "",
    caption: Caption | None = None,
) -> Figure:
    """Three panels of the cloud seen from above, in millimetres with equal aspect and a scale bar:
    the colour composite (bands named, one stretch), the height (colour bar in mm, range the 1st-99th
    percentile so a stray point does not set the scale) and NDVI (colour bar). Axis names follow the
    cloud's frame and the station family (:func:`_axis_labels`)."""
    pts = np.asarray(cloud.points_mm, float)
    ok = np.all(np.isfinite(pts), 1)
    pts, spectra, vi = pts[ok], np.asarray(cloud.spectra)[ok], np.asarray(ndvi_values, float)[ok]
    fig = _new_figure((15, 5.6))
    _suptitle(fig, f"top view of the cloud, {len(pts)} points", caption, title)
    axes = fig.subplots(1, 3, sharex=True, sharey=True)
    family = caption.family if caption is not None else "pushbroom"
    xlab, ylab, zlab = _axis_labels(cloud.frame or "station", family)
    if len(pts) == 0:
        for ax in axes:
            ax.text(0.5, 0.5, "no points", ha="center", transform=ax.transAxes)
            ax.set_xlabel(xlab)
        axes[0].set_ylabel(ylab)
        _place(fig, left=0.9, right=0.3, bottom=0.65, wspace=0.3)
        return fig
    if cell_mm is None:  # about the points' own spacing
        span = max(np.ptp(pts[:, 0]), np.ptp(pts[:, 1]), 1.0)
        cell_mm = max(span / np.sqrt(len(pts)) * 1.2, 0.25)
    rgb, nm, true = composite(spectra, cloud.wavelengths_nm, offset=offset)
    img, ext = _top_raster(pts, rgb, cell_mm)
    img = np.where(np.isnan(img), 0.15, img)  # no point: dark grey
    axes[0].imshow(img, extent=ext, interpolation="nearest")
    kind = "true colour" if true else "false colour"
    q = "reflectance" if cloud.quantity == "reflectance" else "DN"
    axes[0].set_title(
        f"{kind} ({q}, one stretch)\nR {nm[0]:.0f} nm, G {nm[1]:.0f} nm, B {nm[2]:.0f} nm"
    )
    z = pts[:, 2]
    zimg, _ = _top_raster(pts, z, cell_mm)
    zlo, zhi = robust_range(z)
    im = axes[1].imshow(
        zimg, extent=ext, interpolation="nearest", cmap="viridis", vmin=zlo, vmax=zhi
    )
    fig.colorbar(im, ax=axes[1], label=zlab, shrink=0.85, extend="both")
    axes[1].set_title("height (highest point per cell)\ncolour range: 1st-99th percentile")
    vimg, _ = _top_raster(pts, vi, cell_mm)
    im = axes[2].imshow(
        vimg, extent=ext, interpolation="nearest", cmap="RdYlGn", vmin=-0.2, vmax=1.0
    )
    fig.colorbar(im, ax=axes[2], label="NDVI (R800, R670)", shrink=0.85)
    axes[2].set_title("NDVI\n(each point's spectrum)")
    for ax in axes:
        ax.set_aspect("equal")
        ax.set_facecolor("0.15")
        ax.set_xlabel(xlab)
        _scale_bar(ax, ext)
    axes[0].set_ylabel(ylab)
    # the colour bars sit in their panels' slots; their ticks and labels need the gaps
    _place(fig, left=0.8, right=0.85, bottom=0.6, wspace=0.8)
    return fig


def plant_figure(
    path: str | Path,
    cloud: SpectralCloud,
    ndvi_values: np.ndarray,
    *,
    depth_mm: np.ndarray | None = None,
    offset: float = 0.0,
    cell_mm: float | None = None,
    title: str = "",
    caption: Caption | None = None,
) -> Path:
    """:func:`make_plant_figure` written to ``path`` (PNG)."""
    return _save(
        make_plant_figure(
            cloud, ndvi_values, offset=offset, cell_mm=cell_mm, title=title, caption=caption
        ),
        Path(path),
    )


def make_depth_figure(
    depth_mm: np.ndarray,
    title: str = "depth frame",
    caption: Caption | None = None,
    sensor: str = "depth sensor",
) -> Figure:
    """A depth frame with its colour bar in mm (pixel axes: the sensor's own image; range the
    1st-99th percentile of the valid depths)."""
    z = np.asarray(depth_mm, float)
    fig = _new_figure((6.4, 5.4))
    _suptitle(fig, title, caption)
    ax = fig.subplots()
    lo, hi = robust_range(z[np.isfinite(z) & (z > 0)])
    im = ax.imshow(
        np.where(z > 0, z, np.nan), cmap="turbo_r", vmin=lo, vmax=hi, interpolation="nearest"
    )
    fig.colorbar(im, ax=ax, label=f"distance from the {sensor} (mm)", extend="both")
    ax.set(
        title="near: red, far: blue; black: no depth; range 1st-99th percentile",
        xlabel="column (px)",
        ylabel="row (px)",
    )
    ax.title.set_fontsize(9)
    ax.set_facecolor("black")
    _place(fig, left=0.8, right=1.0, bottom=0.6)
    return fig


def depth_figure(
    path: str | Path,
    depth_mm: np.ndarray,
    title: str = "depth frame",
    caption: Caption | None = None,
) -> Path:
    """:func:`make_depth_figure` written to ``path`` (PNG)."""
    return _save(make_depth_figure(depth_mm, title, caption), Path(path))


def spectra_panel(
    ax,
    wavelengths_nm: np.ndarray,
    series: dict[str, np.ndarray],
    ylabel: str,
    mask: str,
    centres: dict[str, np.ndarray] | None = None,
) -> bool:
    """Median (or the given ``centres``, e.g. the traits' mean spectra) and interquartile band of
    each series of spectra (n, B); the title says which, n and the mask, a legend only when there
    is more than one series. True when the legend sits beside the panel (room for it on the
    right)."""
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
    if len(series) > 3:  # beside the panel: a legend inside would cover the curves
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    elif len(series) > 1:
        ax.legend(fontsize=8)
    n_txt = f"n = {ns[0]} points" if len(ns) == 1 else f"n = {', '.join(str(n) for n in ns)} points"
    what = "median" if centres is None else "mean (as in traits.csv)"
    ax.set_title(f"{what} and interquartile range; {n_txt}\nmask: {mask}", fontsize=9)
    ax.set(xlabel="wavelength (nm)", ylabel=ylabel)
    return len(series) > 3


def composite_note(nm: list[float], true: bool) -> str:
    """``false colour: R 950 nm, G 800 nm, B 650 nm`` (the bands of a composite, named)."""
    kind = "true colour" if true else "false colour (near-infrared bands shown as red, green, blue)"
    return f"{kind}: R {nm[0]:.0f} nm, G {nm[1]:.0f} nm, B {nm[2]:.0f} nm"


def make_scan_preview(
    rgb: np.ndarray, nm: list[float], true: bool, caption: Caption | None = None
) -> Figure:
    """A pushbroom scan's composite (lines down, pixels across), its bands named and its axes in
    the camera's own units (line spacing is the stage's step, not the pixel pitch: no scale bar)."""
    img = np.asarray(rgb)
    fig = _new_figure((7.5, 6.2), dpi=90)
    _suptitle(fig, "scan preview", caption)
    ax = fig.subplots()
    ax.imshow(img, aspect="auto", interpolation="nearest")
    ax.set_title(
        composite_note(nm, true) + "\neach channel stretched to its 1st-99th percentile", fontsize=9
    )
    ax.set(
        xlabel="pixel along the slit (across the stage travel)",
        ylabel="line (scan order, along the stage travel)",
    )
    _place(fig, left=0.8, right=0.25, bottom=0.6)
    return fig


def _sheet_grid(n: int) -> tuple[int, int]:
    cols = min(n, 5)
    return int(np.ceil(n / cols)), cols


def _view_title(k: int, angles_deg: list[float] | None) -> str:
    return f"view {k}" + (
        f" ({angles_deg[k]:.0f}°)" if angles_deg is not None and k < len(angles_deg) else ""
    )


def make_view_sheet(
    images: list[np.ndarray],
    nm: list[float],
    true: bool,
    caption: Caption | None = None,
    angles_deg: list[float] | None = None,
) -> Figure:
    """Every view's composite on one sheet (view number and holder angle over each), bands named once."""
    rows, cols = _sheet_grid(len(images))
    h, w = np.asarray(images[0]).shape[:2] if images else (1, 1)
    fig = _new_figure((3.0 * cols, 3.0 * rows * h / w + 1.2), dpi=80)
    _suptitle(
        fig,
        "snapshot preview, "
        + composite_note(nm, true)
        + "; each channel stretched to its 1st-99th "
        "percentile",
        caption,
    )
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    for k, ax in enumerate(axes):
        if k >= len(images):
            ax.set_axis_off()
            continue
        ax.imshow(images[k], interpolation="nearest")
        ax.set_title(_view_title(k, angles_deg), fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    axes[(rows - 1) * cols].set(xlabel="column (px)", ylabel="row (px)")
    _place(fig, left=0.35, right=0.1, bottom=0.35, wspace=0.1, hspace=0.3)
    return fig


def make_depth_sheet(
    depths: list[np.ndarray],
    caption: Caption | None = None,
    sensor: str = "RGB-D camera",
    angles_deg: list[float] | None = None,
) -> Figure:
    """Every view's depth frame on one sheet with one colour range (1st-99th percentile of all
    views' valid depths) and one colour bar in mm."""
    rows, cols = _sheet_grid(len(depths))
    h, w = np.asarray(depths[0]).shape[:2] if depths else (1, 1)
    fig = _new_figure((3.0 * cols + 1.0, 3.0 * rows * h / w + 1.2), dpi=80)
    _suptitle(fig, "depth of each view (black: no depth)", caption)
    valid = [np.asarray(d, float)[np.isfinite(d) & (np.asarray(d, float) > 0)] for d in depths]
    lo, hi = robust_range(np.concatenate(valid) if valid else np.zeros(0))
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False))
    im = None
    for k, ax in enumerate(axes.ravel()):
        if k >= len(depths):
            ax.set_axis_off()
            continue
        z = np.asarray(depths[k], float)
        im = ax.imshow(
            np.where(z > 0, z, np.nan), cmap="turbo_r", vmin=lo, vmax=hi, interpolation="nearest"
        )
        ax.set_facecolor("black")
        ax.set_title(_view_title(k, angles_deg), fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    axes.ravel()[(rows - 1) * cols].set(xlabel="column (px)", ylabel="row (px)")
    # before the colour bar: it takes its room from the panels' places as they are
    _place(fig, left=0.35, right=0.85, bottom=0.35, wspace=0.1, hspace=0.3)
    if im is not None:
        fig.colorbar(
            im, ax=axes, label=f"distance from the {sensor} (mm)", shrink=0.8, extend="both"
        )
    return fig


def save_figure(fig: Figure, path: str | Path) -> Path:
    """Write ``fig`` as PNG (atomically: a reader never sees half a file)."""
    return _save(fig, Path(path))


MANY_VIEWS = 4  # more series than this: one colour scale for the views, no legend


def _views_panel(
    fig: Figure,
    ax,
    wavelengths_nm: np.ndarray,
    series: list[np.ndarray],
    names: list[str],
    ylabel: str,
    mask: str,
    label: str,
) -> None:
    """Many views' spectra in one panel that stays readable: the pooled interquartile band in grey,
    each view's median a thin line coloured by its view number (one colour bar, no legend)."""
    import matplotlib

    w = np.asarray(wavelengths_nm, float)
    pooled = [np.asarray(x, float) for x in series if len(x)]
    if pooled:
        q1, q3 = np.nanpercentile(np.concatenate(pooled), (25, 75), axis=0)
        ax.fill_between(
            w, q1, q3, color="0.6", alpha=0.35, linewidth=0, label="all views: interquartile range"
        )
    cmap = matplotlib.colormaps["viridis"]
    norm = matplotlib.colors.Normalize(0, max(len(series) - 1, 1))
    for k, x in enumerate(series):
        if len(x):
            ax.plot(w, np.nanmedian(np.asarray(x, float), axis=0), color=cmap(norm(k)), lw=0.9)
    sm = matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(
        sm,
        ax=ax,
        label="view (median of each)",
        ticks=range(0, len(series), max(1, len(series) // 5)),
    )
    n = sum(len(x) for x in series)
    ax.set_title(
        f"{label}\nmedian per view, grey: all views' IQR; n = {n} points\nmask: {mask}", fontsize=9
    )
    ax.set(xlabel="wavelength (nm)", ylabel=ylabel)


def make_correction_figure(
    wavelengths_nm: np.ndarray,
    before: list[np.ndarray],
    after: list[np.ndarray],
    view_names: list[str] | None = None,
    caption: Caption | None = None,
) -> Figure:
    """Before (signal rate) and after (reflectance) the light-field correction, labelled so; a
    one-view station has no "view 0" label; many views share one colour scale instead of a legend
    that would cover the curves."""
    names = view_names or (
        [f"view {k}" for k in range(len(before))] if len(before) > 1 else ["plant"]
    )
    fig = _new_figure((12, 4.8), dpi=95)
    _suptitle(fig, "light-field reflectance correction", caption)
    ax = fig.subplots(1, 2)
    panels = [
        (
            ax[0],
            before,
            "signal rate (DN/ms above dark)",
            "plant points (NDVI mask)",
            "BEFORE the correction: signal rate",
        ),
        (
            ax[1],
            after,
            "reflectance (1)",
            "plant points without correction flags",
            "AFTER the correction: reflectance",
        ),
    ]
    bar = legend = False  # a colour bar (in the panel's place) or a legend right of each panel
    for a, series, ylab, mask, label in panels:
        if len(series) > MANY_VIEWS:
            _views_panel(fig, a, wavelengths_nm, series, names, ylab, mask, label)
            bar = True
        else:
            legend |= spectra_panel(a, wavelengths_nm, dict(zip(names, series)), ylab, mask)
            a.set_title(f"{label}\n{a.get_title()}", fontsize=9)
    finite = [np.asarray(x, float) for x in after if len(x)]
    hi = float(np.nanpercentile(np.concatenate(finite), 99.5)) if finite else 1.0
    ax[1].set_ylim(0, max(1.0, hi * 1.05) if np.isfinite(hi) else 1.0)
    right, gap = (1.3, 2.05) if legend else (0.75, 1.55) if bar else (0.25, 1.0)
    _place(fig, left=0.85, right=right, bottom=0.6, wspace=gap)
    return fig


def correction_figure(
    path: str | Path,
    wavelengths_nm: np.ndarray,
    before: list[np.ndarray],
    after: list[np.ndarray],
    view_names: list[str] | None = None,
    caption: Caption | None = None,
) -> Path:
    """:func:`make_correction_figure` written to ``path`` (PNG)."""
    return _save(
        make_correction_figure(wavelengths_nm, before, after, view_names, caption), Path(path)
    )


def leaf_spectra_figure(
    path: str | Path,
    cloud: SpectralCloud,
    labels: np.ndarray,
    title: str = "",
    caption: Caption | None = None,
) -> Path:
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
    mask = "points of each labelled leaf (traits stage)" + (
        " without correction flags" if flags is not None else ""
    )
    spectra = np.asarray(cloud.spectra)
    series: dict[str, np.ndarray] = {}
    centres: dict[str, np.ndarray] = {}
    for i in ids:
        spec = leaf_spectrum(cloud, labels == i, clean)
        series[f"leaf {i}"] = spectra[spec.points]
        centres[f"leaf {i}"] = spec.mean
    fig = Figure(figsize=(7, 4.2), dpi=95)
    ax = fig.subplots()
    q = "reflectance (1)" if cloud.quantity == "reflectance" else "DN"
    if series:
        beside = spectra_panel(ax, cloud.wavelengths_nm, series, q, mask, centres)
    else:
        beside = spectra_panel(
            ax, cloud.wavelengths_nm, {"plant": np.zeros((0, len(cloud.wavelengths_nm)))}, q, mask
        )
    _suptitle(fig, f"spectra of each leaf ({len(ids)} leaves)", caption, title)
    _place(fig, left=0.85, right=1.3 if beside else 0.25, bottom=0.6)
    return _save(fig, Path(path))
