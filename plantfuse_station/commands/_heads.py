"""Which heads a per-head calibration command (``calibrate white``, ``calibrate spectral``) runs
on, and where each head's file goes."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from plantfuse_station.config import StationConfig


def heads_to_calibrate(cfg: StationConfig, head: str | None) -> tuple[list[str | None], str]:
    """The heads to calibrate in turn (``[None]`` on a one-head station) and '' , or ``[]`` and
    the one-line problem when ``--head`` names no head of the station."""
    names = cfg.head_names()
    if head is not None and head not in names:
        return [], f"--head {head}: station {cfg.station_id!r} has heads {names}"
    if head is not None:
        return [head], ""
    return (list(names) if cfg.devices.multi_head else [None]), ""


def head_output_path(
    out: str | None,
    cfg: StationConfig,
    head: str | None,
    several: bool,
    default_path: Callable[[StationConfig, str | None], Path],
) -> Path:
    """Where head ``head``'s file goes: ``--out`` (one head, or the primary head of several),
    another head's default name in ``--out``'s folder, else ``default_path(cfg, head)``."""
    if not out:
        return default_path(cfg, head)
    if several and head is not None and head != cfg.head_names()[0]:
        return Path(out).parent / default_path(cfg, head).name
    return Path(out)
