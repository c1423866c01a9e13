"""plantfuse: acquisition daemon and processing for close-range plant phenotyping.

Each subcommand lives in :mod:`plantfuse_station.commands`
as a module with ``register(subparsers)``; the module list is below."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

COMMAND_MODULES = [
    "plantfuse_station.commands.config_check",
    "plantfuse_station.commands.capture",
    "plantfuse_station.commands.calibrate",
    "plantfuse_station.commands.run",
    "plantfuse_station.commands.status",
    "plantfuse_station.commands.replay",
    "plantfuse_station.commands.inspect",
    "plantfuse_station.commands.reprocess",
    "plantfuse_station.commands.recover",
    "plantfuse_station.commands.calibrate_reference",
    "plantfuse_station.commands.calibrate_registration",
    "plantfuse_station.commands.calibrate_spectral",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="plantfuse", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
