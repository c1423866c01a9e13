"""plantfuse: acquisition daemon and processing for close-range plant phenotyping.

Each subcommand lives in :mod:`plantfuse_station.commands`
as a module with ``register(subparsers)``; the module list is below."""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import signal
import sys

COMMAND_MODULES = [
    "plantfuse_station.commands.config_check",
    "plantfuse_station.commands.capture",
    "plantfuse_station.commands.calibrate",
    "plantfuse_station.commands.calibrate_heads",  # after calibrate: its gauge verb's heads form
    "plantfuse_station.commands.run",
    "plantfuse_station.commands.status",
    "plantfuse_station.commands.daemon_control",
    "plantfuse_station.commands.replay",
    "plantfuse_station.commands.inspect",
    "plantfuse_station.commands.reprocess",
    "plantfuse_station.commands.recover",
    "plantfuse_station.commands.calibrate_reference",
    "plantfuse_station.commands.calibrate_registration",
    "plantfuse_station.commands.calibrate_intrinsics",
    "plantfuse_station.commands.calibrate_lamps",
    "plantfuse_station.commands.devices",
    "plantfuse_station.commands.calibrate_spectral",
    "plantfuse_station.commands.calibrate_white",
    "plantfuse_station.commands.sim",
    "plantfuse_station.commands.calibrate_all",
]


def _global_options(parser: argparse.ArgumentParser, suppress: bool) -> None:
    """``-v`` and ``--log-file``, accepted before and after the subcommand (the subparser's copy
    does not overwrite a value given before it: its default is SUPPRESS)."""
    default = argparse.SUPPRESS if suppress else None
    parser.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=argparse.SUPPRESS if suppress else 0,
        help="more log output; tracebacks of errors (-vv: debug)",
    )
    parser.add_argument(
        "--log-file",
        default=default,
        metavar="PATH",
        help="also write the log (INFO and up, tracebacks) to PATH",
    )
    parser.add_argument(
        "--log-format",
        choices=["text", "json"],
        default=default,
        help="log line format of --log-file (json: one object a line, for journald / shippers)",
    )


def _with_global_options(sub: argparse._SubParsersAction) -> None:
    """Every (sub-)subcommand made through ``sub`` takes the global options too."""
    real_add = sub.add_parser

    def add_parser(*a, **kw):
        p = real_add(*a, **kw)
        _global_options(p, suppress=True)
        real_subparsers = p.add_subparsers

        def add_subparsers(*sa, **skw):
            nested = real_subparsers(*sa, **skw)
            _with_global_options(nested)
            return nested

        p.add_subparsers = add_subparsers
        return p

    sub.add_parser = add_parser  # type: ignore[method-assign]


def build_parser() -> argparse.ArgumentParser:
    from plantfuse_station import __version__

    parser = argparse.ArgumentParser(prog="plantfuse", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"plantfuse {__version__}")
    _global_options(parser, suppress=False)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _with_global_options(sub)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from plantfuse_station.logs import setup_logging
    from plantfuse_station.acquisition.station_lock import StationBusy
    from plantfuse_station.operation.signals import SignalExit, install_early

    install_early()
    args = None
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        setup_logging(
            args.verbose,
            getattr(args, "log_file", None),
            getattr(args, "log_format", None) or "text",
        )
        return int(args.func(args) or 0)
    except SignalExit as e:
        _say(f"plantfuse: stopped by {e.name}")
        return e.exit_code
    except StationBusy as e:  # another owner: one line, no device touched
        from plantfuse_station.exit_codes import Exit

        _say(f"plantfuse: {e}")
        return Exit.STATION_BUSY
    except KeyboardInterrupt:
        _say("plantfuse: interrupted")
        return 130
    except BrokenPipeError:  # `plantfuse status | head`: the reader left; not an error of ours
        _quiet_stdout()
        return 0
    except OSError as e:
        import errno

        if e.errno != errno.EIO or not any(os.isatty(fd) for fd in (0, 1, 2)):
            return _unexpected(e, args)
        return 128 + int(signal.SIGHUP)  # EIO on our terminal: it was closed (SIGHUP follows)
    except Exception as e:  # noqa: BLE001 - one line for the operator, the traceback in the log / with -v
        return _unexpected(e, args)


def _unexpected(e: BaseException, args) -> int:
    from plantfuse_station.exit_codes import Exit
    from plantfuse_station.operation.signals import RECEIVED, SignalExit

    if RECEIVED:  # the signal's exception was turned into another on its way (an import's "initialization failed")
        _say(f"plantfuse: stopped by {RECEIVED[0]}")
        return SignalExit(RECEIVED[0]).exit_code
    cause: BaseException | None = e
    while cause is not None:  # a signal that came during an import surfaces as ImportError
        if isinstance(cause, SignalExit):
            _say(f"plantfuse: stopped by {cause.name}")
            return cause.exit_code
        cause = cause.__cause__ or cause.__context__

    logging.getLogger("plantfuse").error("unexpected error", exc_info=e, extra={"console": False})
    verbose = bool(args is not None and getattr(args, "verbose", 0))
    _say(
        f"plantfuse: error: {type(e).__name__}: {e}"
        + ("" if verbose else " (run with -v for the traceback)")
    )
    if verbose:
        import traceback

        traceback.print_exception(e)
    return Exit.ERROR


def _say(line: str) -> None:
    try:
        print(line, file=sys.stderr)
    except OSError:  # the terminal is gone
        pass


def _quiet_stdout() -> None:
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except OSError:
        pass


if __name__ == "__main__":
    sys.exit(main())
