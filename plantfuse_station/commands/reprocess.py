"""``plantfuse reprocess DIR_OR_GLOB... --out DIR``: replay many captures through the pipeline."""

from __future__ import annotations

import argparse
import sys

from plantfuse_station.recordings.reprocess import (
    DEFAULT_TASKS_PER_CHILD,
    WORKER_LOG,
    ReprocessError,
    Result,
    RunReport,
    reprocess,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reprocess",
        help="replay many MCAP captures through the pipeline (resumable; local or Dask)",
        description="Replay every MCAP capture found in DIR_OR_GLOB through the processing pipeline. "
        "A capture whose inputs, calibration, reference model, stages and software are "
        "unchanged since its product was made is skipped; products are written atomically.",
    )
    p.add_argument(
        "sources",
        nargs="+",
        metavar="DIR_OR_GLOB",
        help="folders (searched recursively), glob patterns ('season/**/*.mcap') or files",
    )
    p.add_argument(
        "--out", required=True, metavar="DIR", help="product folder (one sub-folder per capture)"
    )
    p.add_argument(
        "--calibration",
        metavar="CALIB.json",
        help="use this calibration instead of the one recorded in each capture",
    )
    p.add_argument(
        "--reference-model", metavar="PATH", help="reference model (file or folder) for correction"
    )
    p.add_argument(
        "--input-file",
        action="append",
        default=[],
        metavar="PATH",
        help="a file the stages read beyond the capture (e.g. the station geometry file); "
        "its content is part of each capture's key, so changing it reprocesses",
    )
    p.add_argument(
        "--stages",
        default=None,
        type=_stages,
        help="comma-separated stages, in order, e.g. fusion,correction,traits "
        "(default: the stages each capture's recorded station config names)",
    )
    p.add_argument(
        "--stage-module",
        action="append",
        default=[],
        metavar="MODULE",
        help="import MODULE on the workers first (extra stages that register themselves)",
    )
    p.add_argument(
        "--workers",
        type=_positive,
        default=None,
        metavar="N",
        help="local worker processes (default: the CPUs available)",
    )
    p.add_argument(
        "--tasks-per-worker",
        type=_positive,
        default=DEFAULT_TASKS_PER_CHILD,
        metavar="N",
        help="replace a local worker process after N captures, bounding its memory "
        f"(default {DEFAULT_TASKS_PER_CHILD})",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run on a Dask distributed cluster (e.g. tcp://head:8786) instead of local processes; "
        "the captures and --out must be on a file system every worker sees",
    )
    p.add_argument("--force", action="store_true", help="reprocess even unchanged captures")
    p.add_argument(
        "--rehash",
        action="store_true",
        help="hash every capture again instead of trusting the digest cache (inode, size, mtime, ctime)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _stages(text: str) -> list[str]:
    stages = [s.strip() for s in text.split(",") if s.strip()]
    if not stages:
        raise argparse.ArgumentTypeError(f"no stage names in {text!r}")
    return stages


def _positive(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {n}")
    return n


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    console = Console(stderr=True)
    progress = Progress(
        TextColumn("reprocess"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[tally]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        disable=args.no_progress or not console.is_terminal,
    )
    tally = {"done": 0, "skipped": 0, "failed": 0}
    task = None

    def on_start(n: int) -> None:
        nonlocal task
        task = progress.add_task("reprocess", total=n, tally="")

    def on_result(res: Result) -> None:
        tally[res.outcome] = tally.get(res.outcome, 0) + 1
        if task is not None:  # on_start comes first and makes the bar
            progress.update(task, advance=1, tally=" ".join(f"{k} {v}" for k, v in tally.items()))
        if res.outcome == "failed" and progress.disable:
            console.print(f"failed: {res.capture}: {res.reason}", markup=False, highlight=False)

    try:
        with progress:
            report = reprocess(
                args.sources,
                args.out,
                stages=args.stages,
                calibration=args.calibration,
                reference_model=args.reference_model,
                workers=args.workers,
                scheduler=args.scheduler,
                tasks_per_child=args.tasks_per_worker,
                stage_modules=args.stage_module,
                force=args.force,
                input_files=args.input_file,
                rehash=args.rehash,
                on_start=on_start,
                on_result=on_result,
            )
    except ReprocessError as e:
        print(f"plantfuse reprocess: {e}", file=sys.stderr)
        return 2
    print_summary(report, Console())
    return 1 if report.failed else 0


def print_summary(report: RunReport, console) -> None:
    from rich.table import Table

    console.print(
        f"reprocess: {len(report.results)} capture(s) in {report.seconds:.1f} s on {report.executor}",
        markup=False,
        highlight=False,
    )
    table = Table()
    table.add_column("outcome")
    table.add_column("captures", justify="right")
    for outcome in ("done", "skipped", "failed"):
        table.add_row(outcome, str(report.count(outcome)))
    console.print(table)
    if report.failed:
        fails = Table(title="failed captures")
        fails.add_column("capture", overflow="fold", min_width=20)
        fails.add_column("reason", overflow="fold")
        for r in report.failed:
            fails.add_row(r.capture, r.reason)
        console.print(fails)
    console.print(f"products: {report.out_dir}", markup=False, highlight=False)
    log_file = report.out_dir / WORKER_LOG
    if report.failed and log_file.exists():
        console.print(f"worker log (tracebacks): {log_file}", markup=False, highlight=False)
    console.print(
        f"index: {report.index_csv}"
        + (f", {report.index_parquet}" if report.index_parquet else ""),
        markup=False,
        highlight=False,
    )
