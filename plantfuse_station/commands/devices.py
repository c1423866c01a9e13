"""``plantfuse devices list`` and ``plantfuse devices check --config STATION``: bring-up tools
(docs/hardware.md)."""

from __future__ import annotations

import argparse
import json
import sys

from plantfuse_station.config import ConfigError, load_station
from plantfuse_station.exit_codes import Exit


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "devices", help="bring-up: list what is plugged in, check a station's devices"
    )
    dsub = p.add_subparsers(dest="devices_command", required=True, metavar="ACTION")
    lst = dsub.add_parser(
        "list",
        help="serial ports, USB relay boards, pylon cameras, RealSense devices, "
        "GenTL producers and vendor SDKs this machine sees",
    )
    lst.add_argument("--json", action="store_true", help="print the rows as JSON")
    lst.set_defaults(func=run_list)
    chk = dsub.add_parser(
        "check",
        help="connect every device of a station, jog the stage, switch the lamps, "
        "grab a frame per camera; leaves everything off and stopped",
    )
    chk.add_argument("--config", required=True, metavar="STATION", help="station file (YAML)")
    chk.add_argument(
        "--timeout", type=float, default=10.0, metavar="S", help="per-device timeout (s)"
    )
    chk.add_argument("--json", action="store_true", help="print the results as JSON")
    chk.set_defaults(func=run_check)


def _table(title: str, columns: list[str], rows: list[list[str]]) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    t = Table(title=title)
    for c in columns:
        t.add_column(c, overflow="fold")
    for r in rows:
        t.add_row(*(escape(c) for c in r))
    Console(width=160).print(t)


def run_list(args: argparse.Namespace) -> int:
    from drivers.discovery import find_all

    found = find_all()
    if args.json:
        print(json.dumps([f.to_dict() for f in found], indent=2))
        return 0
    rows = [
        [
            f.family,
            f.name,
            f.detail,
            " ".join(f"{k}={v}" for k, v in f.ids.items() if v != ""),
            f.problem,
        ]
        for f in found
    ]
    _table("devices this machine sees", ["family", "name", "detail", "ids", "problem"], rows)
    return 0


def run_check(args: argparse.Namespace) -> int:
    from plantfuse_station.acquisition.device_check import check_station
    from plantfuse_station.acquisition.station import run_on_station_clock

    try:
        cfg = load_station(args.config)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return 2
    # a fully simulated station runs on virtual time; anything with real (or emulated) SDKs in real time
    results = run_on_station_clock(cfg, check_station(cfg, args.timeout), virtual=cfg.is_simulated)
    failed = [r for r in results if r.status == "fail"]
    warned = [r for r in results if r.status == "warn"]
    if args.json:
        print(json.dumps([r.to_dict() for r in results], indent=2))
    else:
        label = {"ok": "ok", "warn": "WARN", "fail": "FAIL"}
        rows = [
            [r.device, r.check, label[r.status or "fail"], f"{r.seconds:.2f}", r.detail]
            for r in results
        ]
        _table(
            f"devices check: {cfg.station_id}", ["device", "check", "result", "s", "detail"], rows
        )
        print(
            f"{len(results) - len(failed) - len(warned)} of {len(results)} checks ok, {len(warned)} WARN, "
            f"{len(failed)} FAIL" + (": the station is not fit to capture" if failed else "")
        )
    return int(Exit.REFUSED) if failed else int(Exit.OK)
