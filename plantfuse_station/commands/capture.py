"""``plantfuse capture``: capture one plant now, wait for its processing, print a summary
(``--list-products``: every product file).

If the station's daemon is running, the request is queued through its control socket (the
daemon owns the hardware; this command never fights it), else the capture runs here.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys

from plantfuse_station.commands.capture_summary import format_capture_result
from plantfuse_station.config import ConfigError, load_station
from plantfuse_station.exit_codes import Exit, capture_exit_code


def _plant_id(text: str) -> str:
    from plantfuse_station.plant_ids import plant_id_problem

    if plant_id_problem(text):
        raise argparse.ArgumentTypeError(plant_id_problem(text))
    return text


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("capture", help="capture one plant now (through the daemon if it runs)")
    p.add_argument("--config", required=True, metavar="STATION", help="station file (YAML)")
    p.add_argument(
        "--plant",
        metavar="PLANT_ID",
        type=_plant_id,
        help="plant id (default: the --position name)",
    )
    p.add_argument(
        "--position",
        metavar="NAME",
        help="move the positioner to this named position first (devices.positions)",
    )
    p.add_argument(
        "--out", default=None, metavar="DIR", help="output folder (default: storage.output_dir)"
    )
    p.add_argument(
        "--no-process", action="store_true", help="record only; skip the processing pipeline"
    )
    p.add_argument(
        "--realtime", action="store_true", help="sim stations: pace like the real station"
    )
    p.add_argument(
        "--socket", default=None, help="daemon control socket (default: per-user runtime dir)"
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument(
        "--list-products",
        action="store_true",
        help="list every product file (default: a summary with the main files and pictures)",
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run_capture_command)


def _print_result(res: dict, as_json: bool, list_products: bool = False) -> int:
    """Print a capture result (:mod:`plantfuse_station.commands.capture_summary`: a summary, or
    every product with ``list_products``); the exit code (:mod:`plantfuse_station.exit_codes`),
    also when the terminal is gone (SIGHUP)."""
    code = capture_exit_code(res)
    try:
        if as_json:
            print(json.dumps({**res, "exit_code": int(code)}, indent=2))
        else:
            print("\n".join(format_capture_result(res, list_products)))
    except OSError:  # a closed terminal: the outcome is in the MCAP and the exit code
        pass
    return code


def run_capture_command(args: argparse.Namespace) -> int:
    from plantfuse_station.operation.control import daemon_listening, output_dir, socket_path

    try:
        cfg = load_station(args.config)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return 2
    plant = args.plant or args.position
    if not plant:
        print(
            "give --plant PLANT_ID (or --position NAME, whose name then stands for the plant)",
            file=sys.stderr,
        )
        return 2
    if args.position is not None and cfg.devices.position_problem(args.position):
        print(f"{cfg.station_id}: {cfg.devices.position_problem(args.position)}", file=sys.stderr)
        return 2
    out = output_dir(cfg, args.out)
    from plantfuse_station.commands._checks import output_dir_problem

    problem = output_dir_problem(out, "--out" if args.out else "storage.output_dir")
    if problem:
        print(problem, file=sys.stderr)
        return Exit.USAGE
    sock = socket_path(cfg, args.socket)
    if daemon_listening(sock):
        print(f"daemon running on {sock}: queueing the capture there", file=sys.stderr)
        from plantfuse_station.messages import (
            BadRequest,
            CaptureReply,
            CaptureRequest,
            parse_request,
        )
        from plantfuse_station.operation.control import ask, config_digest

        try:
            req = parse_request(
                {
                    "cmd": "capture",
                    "plant_id": plant,
                    "position": args.position,
                    "out_dir": str(out.resolve())
                    if args.out
                    else None,  # the daemon's root unless --out
                    "process": not args.no_process,
                    "config_digest": config_digest(cfg),
                    "config_path": cfg.source_path,
                }
            )
        except BadRequest as e:
            print(f"plantfuse capture: {e}", file=sys.stderr)
            return Exit.USAGE
        assert isinstance(req, CaptureRequest)
        from plantfuse_station.operation.signals import SignalExit

        try:
            if args.no_progress or args.json:
                reply = asyncio.run(ask(sock, req))
            else:
                from plantfuse_station.progress import CaptureProgress

                with CaptureProgress(f"{cfg.station_id} / {plant} (daemon)") as bar:
                    reply = asyncio.run(ask(sock, req, on_progress=bar.update))
        except (SignalExit, KeyboardInterrupt) as e:
            # the daemon owns the hardware: leaving the client does not stop its capture
            name = e.name if isinstance(e, SignalExit) else "SIGINT"
            where = f" --config {cfg.source_path}" if cfg.source_path else ""
            print(
                f"plantfuse capture: stopped waiting ({name}); the daemon goes on with the capture. "
                f"`plantfuse cancel{where}` stops it safely, `plantfuse status{where}` shows it",
                file=sys.stderr,
            )
            return SignalExit(name).exit_code
        if not isinstance(reply, CaptureReply):
            print(f"daemon refused the capture: {getattr(reply, 'error', reply)}", file=sys.stderr)
            return Exit.DAEMON
        return _print_result(reply.result.to_wire(), args.json, args.list_products)
    from plantfuse_station.acquisition.capture import capture_once

    res = capture_once(
        cfg,
        plant,
        out,
        process=not args.no_process,
        virtual=not args.realtime,
        progress=not args.no_progress and not args.json,
        position=args.position,
    )
    return _print_result(res.to_dict(), args.json, args.list_products)
