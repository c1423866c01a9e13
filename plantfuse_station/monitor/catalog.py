"""What the output folder holds: captures (MCAP + products folder), read for the pages.

Reads only what a page needs (the MCAP's summary metadata ``capture`` and ``outcome``, the
products folder's ``products.json`` and ``traits*.json``), caches it per file version, and never
follows anything outside the output folder (:func:`safe_path`).
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from plantfuse_station.messages import CaptureSummary
from processing.indices import spectral_indices

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".svg")
# the figures made to be read first (processing/figures.py), then the others, the bare previews last
PICTURE_ORDER = (
    "plant",
    "leaf_spectra",
    "quicklook",
    "depth",
    "correction_quicklook",
    "preview_rgb",
    "preview_depth",
)


def _picture_rank(rel: str) -> tuple[int, str]:
    stem = Path(rel).stem
    for k, name in enumerate(PICTURE_ORDER):
        if stem == name or stem.startswith(name + "_view"):
            return k, rel
    return len(PICTURE_ORDER) - 2, rel


DOWNLOAD_KINDS = {
    ".mcap": "MCAP",
    ".ply": "PLY",
    ".hdr": "ENVI header",
    ".img": "ENVI data",
    ".raw": "ENVI data",
    ".csv": "CSV",
    ".json": "JSON",
    ".glb": "glTF",
}


class UnsafePath(ValueError):
    """A requested path that is not a plain file under the output folder."""


def safe_path(root: Path, rel: str) -> Path:
    """``root / rel`` if it is a regular file inside ``root`` with no symlink anywhere on the way.

    Refuses absolute paths, ``..``, NUL bytes, and symlinks (also a symlink folder on the way
    that points back inside: a link is never followed, so nothing can lead out).
    """
    if not rel or "\x00" in rel or rel.startswith(("/", "\\")) or "\\" in rel:
        raise UnsafePath(f"bad path {rel!r}")
    parts = rel.split("/")
    if any(p in ("", ".", "..") for p in parts):
        raise UnsafePath(f"bad path {rel!r}")
    root = Path(os.path.realpath(root))
    p = root
    for part in parts:
        p = p / part
        if p.is_symlink():
            raise UnsafePath(f"{rel!r} goes through a symbolic link")
    if not p.is_file():
        raise UnsafePath(f"{rel!r} is not a file")
    if os.path.commonpath([root, os.path.realpath(p)]) != str(root):
        raise UnsafePath(f"{rel!r} is outside the output folder")
    return p


def _iso(ns: int | None) -> str | None:
    if not ns:
        return None
    return datetime.fromtimestamp(ns / 1e9, tz=timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


@dataclass
class LeafRow:
    leaf_id: int
    area_cm2: float
    inclination_deg: float
    ndvi: float
    pri: float
    ci_red_edge: float
    rep_nm: float


@dataclass
class CaptureInfo:
    capture_id: str
    plant_id: str
    mcap: str  # relative to the output folder
    started_ns: int = 0
    ended_ns: int = 0
    outcome: str = "unknown"
    reason: str = ""
    warnings: list[str] = field(default_factory=list)
    safe_errors: list[str] = field(default_factory=list)
    lines_recorded: int = 0
    lines_lost: int = 0
    products: str | None = None  # products folder, relative
    processing_errors: dict[str, str] = field(default_factory=dict)
    processing_warnings: dict[str, list[str]] = field(default_factory=dict)
    images: list[str] = field(default_factory=list)  # relative paths
    downloads: list[tuple[str, str]] = field(default_factory=list)  # (kind, relative path)
    quantity: str = ""  # of the traits' spectra: reflectance | dn
    leaves: list[LeafRow] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)
    wavelengths_nm: list[float] = field(default_factory=list)
    leaf_spectra: list[list[float]] = field(
        default_factory=list
    )  # per-leaf mean spectrum (traits.json)
    partial: str = ""  # why the products are partial (products.json completeness); "" when whole

    @property
    def started_utc(self) -> str | None:
        return _iso(self.started_ns)

    @property
    def duration_s(self) -> float | None:
        return (
            (self.ended_ns - self.started_ns) / 1e9 if self.ended_ns and self.started_ns else None
        )

    @property
    def thumbnail(self) -> str | None:
        for name in ("quicklook.png", "plant.png", "preview_rgb.png"):
            for img in self.images:
                if img.endswith("/" + name):
                    return img
        return self.images[0] if self.images else None

    def plant_traits(self) -> dict[str, float]:
        """Plant-level figures: total leaf area, area-weighted means of the per-leaf ones; no count
        or total from partial products (lines or views missing)."""
        if not self.leaves:
            return {}
        area = sum(r.area_cm2 for r in self.leaves)
        out: dict[str, float] = {"leaf_count": float(len(self.leaves)), "leaf_area_cm2": area}
        if self.partial:
            out = {"leaf_count": float("nan"), "leaf_area_cm2": float("nan")}
        for key in ("inclination_deg", "ndvi", "pri", "ci_red_edge", "rep_nm"):
            vals = [
                (getattr(r, key), r.area_cm2) for r in self.leaves if math.isfinite(getattr(r, key))
            ]
            w = sum(a for _, a in vals)
            out[key] = sum(v * a for v, a in vals) / w if vals and w > 0 else float("nan")
        return out

    def summary(self) -> CaptureSummary:
        """This capture as the ``/api/captures`` message (non-finite figures as ``None``)."""
        d = asdict(self)
        d.pop("leaf_spectra")
        d.update(
            started_utc=self.started_utc,
            ended_utc=_iso(self.ended_ns),
            duration_s=self.duration_s,
            thumbnail=self.thumbnail,
            plant=_finite(self.plant_traits()),
            leaves=[_finite(asdict(r)) for r in self.leaves],
        )
        return CaptureSummary.model_validate(d)


def _finite(d: dict[str, Any]) -> dict[str, Any]:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def _read_mcap_meta(path: Path) -> dict[str, dict[str, str]]:
    from mcap.reader import make_reader

    out: dict[str, dict[str, str]] = {}
    try:
        with open(path, "rb") as f:
            for m in make_reader(f).iter_metadata():
                if m.name in ("capture", "outcome"):
                    out[m.name] = dict(m.metadata)
    except Exception as e:  # noqa: BLE001 - a capture being written, or a damaged one
        log.debug("no summary metadata in %s: %r", path, e)
    return out


def _read_outcome(info: CaptureInfo, record: dict[str, Any]) -> None:
    """A capture file's outcome metadata (its ``json`` document, else its ``outcome`` field)."""
    try:
        o = json.loads(record.get("json", "{}"))
    except ValueError:
        o = {}
    info.outcome = str(o.get("outcome", record.get("outcome", "unknown")))
    info.reason = str(o.get("reason", ""))
    info.ended_ns = int(o.get("ended_ns") or 0)
    info.started_ns = int(o.get("started_ns") or info.started_ns)
    info.warnings = [str(w) for w in o.get("warnings", [])]
    info.safe_errors = [str(w) for w in o.get("safe_errors", [])]
    info.lines_recorded = int(o.get("lines_recorded", 0))
    info.lines_lost = int(o.get("lines_lost", 0))
    info.plant_id = info.plant_id or str(o.get("plant_id", ""))


def _read_manifest(info: CaptureInfo, path: Path) -> None:
    """``products.json``: the stages' errors and warnings, the metrics, whether the products are
    partial; nothing when it is missing or unreadable."""
    try:
        doc = json.loads(path.read_text())
        info.processing_errors = dict(doc.get("errors", {}))
        info.processing_warnings = {k: list(v) for k, v in doc.get("warnings", {}).items()}
        info.metrics = dict(doc.get("metrics", {}))
        done = doc.get("completeness") or {}
        info.partial = str(done.get("reason") or "partial") if done.get("partial") else ""
    except (OSError, ValueError):
        pass


class Catalog:
    """The captures in ``root`` (newest first), re-read only when their files change."""

    def __init__(self, root: Path) -> None:
        self.root = Path(os.path.realpath(root))
        self._cache: dict[str, tuple[tuple, CaptureInfo]] = {}
        self._lock = threading.Lock()

    def rel(self, p: Path | str) -> str:
        return os.path.relpath(os.path.realpath(p), self.root)

    def _signature(self, mcap: Path, prod: Path) -> tuple:
        sig: list[Any] = []
        for p in (mcap, prod / "products.json"):
            try:
                st = p.stat()
                sig.append((st.st_mtime_ns, st.st_size))
            except OSError:
                sig.append(None)
        return tuple(sig)

    def captures(self, limit: int | None = None) -> list[CaptureInfo]:
        try:
            files = [p for p in self.root.glob("*.mcap") if p.is_file() and not p.is_symlink()]
        except OSError:
            return []
        files.sort(key=lambda p: p.stat().st_mtime_ns, reverse=True)
        if limit is not None:
            files = files[:limit]
        return [self._info(p) for p in files]

    def capture(self, capture_id: str) -> CaptureInfo | None:
        if "/" in capture_id or capture_id.startswith(".") or "\x00" in capture_id:
            return None
        p = self.root / f"{capture_id}.mcap"
        if not p.is_file() or p.is_symlink():
            return None
        return self._info(p)

    def plant(self, plant_id: str) -> list[CaptureInfo]:
        """The plant's captures, oldest first."""
        out = [c for c in self.captures() if c.plant_id == plant_id]
        return sorted(out, key=lambda c: c.started_ns)

    def plants(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for c in self.captures():
            counts[c.plant_id] = counts.get(c.plant_id, 0) + 1
        return counts

    def _info(self, mcap: Path) -> CaptureInfo:
        prod = mcap.with_suffix("")
        sig = self._signature(mcap, prod)
        key = str(mcap)
        with self._lock:
            hit = self._cache.get(key)
            if hit is not None and hit[0] == sig:
                return hit[1]
        info = self._load(mcap, prod)
        with self._lock:
            self._cache[key] = (sig, info)
        return info

    def _load(self, mcap: Path, prod: Path) -> CaptureInfo:
        meta = _read_mcap_meta(mcap)
        cap = meta.get("capture", {})
        info = CaptureInfo(
            capture_id=mcap.stem, plant_id=cap.get("plant_id", ""), mcap=self.rel(mcap)
        )
        info.started_ns = int(cap.get("started_ns") or 0)
        if "outcome" in meta:
            _read_outcome(info, meta["outcome"])
        elif not info.started_ns:
            info.outcome = "recording"
        info.downloads.append(("MCAP", info.mcap))
        if prod.is_dir() and not prod.is_symlink():
            self._load_products(info, prod)
        return info

    def _load_products(self, info: CaptureInfo, prod: Path) -> None:
        """The products folder: its manifest (errors, warnings, metrics, completeness), its
        pictures and downloads, and its traits."""
        info.products = self.rel(prod)
        _read_manifest(info, prod / "products.json")
        for f in sorted(prod.iterdir()):
            if f.is_symlink() or not f.is_file():
                continue
            rel = self.rel(f)
            if f.suffix.lower() in IMAGE_SUFFIXES:
                info.images.append(rel)
            elif f.suffix.lower() in (".ply", ".hdr", ".img", ".raw", ".csv", ".glb"):
                info.downloads.append((DOWNLOAD_KINDS[f.suffix.lower()], rel))
        info.images.sort(key=_picture_rank)
        self._load_traits(info, prod)

    def _load_traits(self, info: CaptureInfo, prod: Path) -> None:
        def num(v: Any) -> float:
            return float("nan") if v is None else float(v)

        for tj in sorted(prod.glob("traits*.json")):
            if tj.name.endswith(".schema.json"):
                continue
            try:
                doc = json.loads(tj.read_text())
            except (OSError, ValueError):
                continue
            wl = doc.get("wavelengths_nm", [])
            info.wavelengths_nm = [float(w) for w in wl]
            info.quantity = str(doc.get("meta", {}).get("quantity", ""))
            info.plant_id = info.plant_id or str(doc.get("meta", {}).get("plant_id", ""))
            for leaf in doc.get("leaves", []):
                spectrum = [num(v) for v in leaf.get("mean_spectrum", [])]
                if len(spectrum) == len(wl):
                    info.leaf_spectra.append(spectrum)
                idx = (
                    spectral_indices(np.asarray(wl, float), np.asarray(spectrum, float))
                    if wl and len(spectrum) == len(wl)
                    else {}
                )
                ndvi, pri, ci = (
                    num(leaf.get(k, idx.get(k))) for k in ("ndvi", "pri", "ci_red_edge")
                )
                info.leaves.append(
                    LeafRow(
                        int(leaf.get("leaf_id", 0)),
                        num(leaf.get("area_cm2")),
                        num(leaf.get("inclination_deg")),
                        ndvi,
                        pri,
                        ci,
                        num(leaf.get("red_edge_position_nm", idx.get("rep_nm"))),
                    )
                )
            break  # one view's table (multiview stations: traits.json of the fused cloud)
