"""Small server-rendered SVG line charts for the pages (no JavaScript, no plotting library per request).

Conventions (Matplotlib's defaults, in short): axis labels name the quantity and its unit; a
legend only when there is more than one series; points drawn as markers so a single capture
shows; the reference of an index under the chart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from html import escape

COLOURS = ["#1b7837", "#762a83", "#2166ac", "#b2182b", "#e08214", "#4d4d4d"]


def _ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    if not math.isfinite(lo) or not math.isfinite(hi):
        return []
    if hi == lo:
        hi, lo = hi + (abs(hi) or 1.0) * 0.05, lo - (abs(lo) or 1.0) * 0.05
    raw = (hi - lo) / n
    mag = 10 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=10 * mag)
    start = math.ceil(lo / step) * step
    out, v = [], start
    while v <= hi + step * 1e-9:
        out.append(round(v, 12))
        v += step
    return out


def _fmt(v: float, ticks: list[float] | None = None) -> str:
    """A tick label with as many decimals as the tick step needs (0.8912, 0.8914, not 0.89, 0.89)."""
    if ticks and len(ticks) > 1:
        step = abs(ticks[1] - ticks[0])
        if step > 0:
            dec = max(0, -math.floor(math.log10(step) + 1e-9))
            while dec < 12 and abs(round(step, dec) - step) > step * 1e-6:  # a 0.0025 step needs 4
                dec += 1
            if abs(v) >= 1e5 or (abs(v) < 1e-3 and v != 0 and step < 1e-4):
                return f"{v:.{max(2, dec - 2)}e}"
            return f"{v:.{dec}f}"
    return "0" if v == 0 else f"{v:.4g}"


@dataclass(frozen=True)
class _Plot:
    """A chart's plotting area (left, top, width, height in SVG units) and the data ranges it shows."""

    left: float
    top: float
    width: float
    height: float
    x0: float
    x1: float
    lo: float
    hi: float

    def sx(self, v: float) -> float:
        span = (self.x1 - self.x0) or 1.0
        return self.left + (
            self.width * (v - self.x0) / span if self.x1 > self.x0 else self.width / 2
        )

    def sy(self, v: float) -> float:
        return self.top + self.height * (1 - (v - self.lo) / (self.hi - self.lo))


def _y_range(ys: list[float], min_span: float) -> tuple[float, float]:
    """The y range shown: the data's, widened to at least ``min_span`` (and 1e-3 of the values:
    float noise must not look like a trend), padded by 8 %."""
    lo, hi = min(ys), max(ys)
    need = max(min_span, 1e-3 * max(abs(lo), abs(hi)))
    if hi - lo < need:
        mid = (hi + lo) / 2
        lo, hi = mid - need / 2, mid + need / 2
    pad = (hi - lo) * 0.08 or (abs(hi) or 1.0) * 0.05
    return lo - pad, hi + pad


def _axes(
    plot: _Plot, x: list[float], x_labels: list[str], y_label: str, total_height: int
) -> list[str]:
    """The frame, the y grid with its ticks and label, and the first and last x labels."""
    ml, mt, pw, ph = plot.left, plot.top, plot.width, plot.height
    parts = [f'<rect x="{ml}" y="{mt}" width="{pw}" height="{ph}" class="frame"/>']
    ticks = _ticks(plot.lo, plot.hi)
    for t in ticks:
        y = plot.sy(t)
        parts.append(
            f'<line x1="{ml}" x2="{ml + pw}" y1="{y:.1f}" y2="{y:.1f}" class="grid"/>'
            f'<text x="{ml - 6}" y="{y + 4:.1f}" class="tick" text-anchor="end">{_fmt(t, ticks)}</text>'
        )
    parts.append(
        f'<text transform="translate(14 {mt + ph / 2}) rotate(-90)" class="axis" '
        f'text-anchor="middle">{escape(y_label)}</text>'
    )
    if x_labels:
        parts.append(
            f'<text x="{plot.sx(x[0]):.1f}" y="{mt + ph + 16}" class="tick" text-anchor="start">'
            f"{escape(x_labels[0])}</text>"
        )
        if len(x) > 1:
            parts.append(
                f'<text x="{plot.sx(x[-1]):.1f}" y="{mt + ph + 16}" class="tick" text-anchor="end">'
                f"{escape(x_labels[-1])}</text>"
            )
    parts.append(
        f'<text x="{ml + pw / 2}" y="{total_height - 8}" class="axis" text-anchor="middle">'
        f"capture time (UTC)</text>"
    )
    return parts


def _series(plot: _Plot, x: list[float], series: dict[str, list[float]]) -> list[str]:
    """Each series as a line with its points (missing values left out); a legend when there are several."""
    parts = []
    for k, (name, vals) in enumerate(series.items()):
        c = COLOURS[k % len(COLOURS)]
        pts = [
            (plot.sx(xi), plot.sy(v))
            for xi, v in zip(x, vals)
            if v is not None and math.isfinite(v)
        ]
        if len(pts) > 1:
            d = " ".join(f"{px:.1f},{py:.1f}" for px, py in pts)
            parts.append(f'<polyline points="{d}" fill="none" stroke="{c}" stroke-width="2"/>')
        for px, py in pts:
            parts.append(f'<circle class="pt" cx="{px:.1f}" cy="{py:.1f}" r="3.5" fill="{c}"/>')
        if len(series) > 1:
            parts.append(
                f'<rect x="{plot.left + 8 + 110 * k}" y="{plot.top + 6}" width="10" height="10" fill="{c}"/>'
                f'<text x="{plot.left + 22 + 110 * k}" y="{plot.top + 15}" class="tick">{escape(name)}</text>'
            )
    return parts


def line_chart(
    x: list[float],
    series: dict[str, list[float]],
    *,
    x_labels: list[str],
    y_label: str,
    title: str,
    note: str = "",
    css_id: str = "",
    width: int = 560,
    height: int = 260,
    min_span: float = 0.0,
) -> str:
    """An SVG chart of ``series`` (name -> y values, NaN = missing) against ``x`` (e.g. capture times),
    with ``x_labels`` under the first and last point."""
    ml, mr, mt, mb = 62, 14, 30, 46
    pw, ph = width - ml - mr, height - mt - mb
    ys = [v for vals in series.values() for v in vals if v is not None and math.isfinite(v)]
    parts = [
        f'<svg class="chart" id="{escape(css_id)}" viewBox="0 0 {width} {height}" role="img" '
        f'aria-label="{escape(title)}" xmlns="http://www.w3.org/2000/svg">',
        f'<text x="{ml}" y="18" class="title">{escape(title)}</text>',
    ]
    if not ys or not x:
        parts.append(
            f'<text x="{ml + 10}" y="{mt + ph / 2}" class="empty">no values yet</text></svg>'
        )
        return "".join(parts)
    lo, hi = _y_range(ys, min_span)
    plot = _Plot(ml, mt, pw, ph, min(x), max(x), lo, hi)
    parts += _axes(plot, x, x_labels, y_label, height)
    parts += _series(plot, x, series)
    parts.append("</svg>")
    if note:
        parts.append(f'<p class="note">{escape(note)}</p>')
    return '<div class="chartbox">' + "".join(parts) + "</div>"


def band_chart(
    wavelengths: list[float],
    median: list[float],
    q1: list[float],
    q3: list[float],
    *,
    y_label: str,
    title: str,
    note: str,
    width: int = 560,
    height: int = 260,
) -> str:
    """Median spectrum with its interquartile band (one series: no legend)."""
    ml, mr, mt, mb = 62, 14, 30, 46
    pw, ph = width - ml - mr, height - mt - mb
    vals = [v for v in (*q1, *q3, *median) if math.isfinite(v)]
    parts = [
        f'<svg class="chart" id="spectra" viewBox="0 0 {width} {height}" role="img" aria-label="{escape(title)}"'
        f' xmlns="http://www.w3.org/2000/svg"><text x="{ml}" y="18" class="title">{escape(title)}</text>'
    ]
    if not vals or len(wavelengths) < 2:
        parts.append(f'<text x="{ml + 10}" y="{mt + ph / 2}" class="empty">no spectra</text></svg>')
        return "".join(parts)
    lo, hi = min(vals), max(vals)
    pad = (hi - lo) * 0.08 or 0.05
    lo, hi = lo - pad, hi + pad
    w0, w1 = min(wavelengths), max(wavelengths)

    def sx(v: float) -> float:
        return ml + pw * (v - w0) / (w1 - w0)

    def sy(v: float) -> float:
        return mt + ph * (1 - (v - lo) / (hi - lo))

    parts.append(f'<rect x="{ml}" y="{mt}" width="{pw}" height="{ph}" class="frame"/>')
    ticks = _ticks(lo, hi)
    for t in ticks:
        parts.append(
            f'<line x1="{ml}" x2="{ml + pw}" y1="{sy(t):.1f}" y2="{sy(t):.1f}" class="grid"/>'
            f'<text x="{ml - 6}" y="{sy(t) + 4:.1f}" class="tick" text-anchor="end">{_fmt(t, ticks)}</text>'
        )
    wticks = _ticks(w0, w1)
    for t in wticks:
        parts.append(
            f'<text x="{sx(t):.1f}" y="{mt + ph + 16}" class="tick" text-anchor="middle">{_fmt(t, wticks)}'
            f"</text>"
        )
    upper = " ".join(f"{sx(w):.1f},{sy(v):.1f}" for w, v in zip(wavelengths, q3))
    lower = " ".join(f"{sx(w):.1f},{sy(v):.1f}" for w, v in reversed(list(zip(wavelengths, q1))))
    parts.append(
        f'<polygon points="{upper} {lower}" fill="#1b7837" fill-opacity="0.25" stroke="none"/>'
    )
    med = " ".join(f"{sx(w):.1f},{sy(v):.1f}" for w, v in zip(wavelengths, median))
    parts.append(f'<polyline points="{med}" fill="none" stroke="#1b7837" stroke-width="2"/>')
    parts.append(
        f'<text transform="translate(14 {mt + ph / 2}) rotate(-90)" class="axis" text-anchor="middle">'
        f'{escape(y_label)}</text><text x="{ml + pw / 2}" y="{height - 8}" class="axis" '
        f'text-anchor="middle">wavelength (nm)</text></svg><p class="note">{escape(note)}</p>'
    )
    return "".join(parts)
