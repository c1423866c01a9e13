"""Benchmark runner.

Each ``benchmarks/bench_NAME.py`` defines ``run() -> list[Figure]``; the runner prints every
figure as ``name: value unit`` and writes ``benchmarks/results/NAME.json`` (a flat map of figure
name to number) and ``NAME.run.json`` (commit, date, machine load: where the figures came from).
Results are committed; ``python scripts/figures_table.py`` writes README's table from them.
With no names, every benchmark runs.

``--smoke`` runs each benchmark's smoke form, ``run(smoke=True)``: sizes, counts and durations
shrunk to seconds so that a broken benchmark shows in CI (tests/test_benchmarks_smoke.py); its
figures say only that the benchmark runs, so they go to a temporary folder (``--out``), never
over ``benchmarks/results``.
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import inspect
import json
import os
import pkgutil
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import Figure

HERE = Path(__file__).parent


def discover() -> list[str]:
    return sorted(
        m.name[len("bench_") :]
        for m in pkgutil.iter_modules([str(HERE)])
        if m.name.startswith("bench_")
    )


def _git(*args: str) -> str:
    try:
        return subprocess.run(
            ["git", *args], cwd=HERE.parent, capture_output=True, text=True, timeout=30
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def source_state() -> tuple[str, bool]:
    """(commit, dirty): the checkout's HEAD and whether tracked files (results aside) differ from it."""
    dirty = bool(
        _git("status", "--porcelain", "--untracked-files=no", "--", ".", ":!benchmarks/results")
    )
    return _git("rev-parse", "HEAD") or "unknown", dirty


def run_record(
    name: str,
    quick: bool,
    load_start: float,
    seconds: float,
    source: tuple[str, bool] | None = None,
    cpu_seconds: float | None = None,
    load_processes: int = 0,
) -> dict:
    """Where a result came from: the commit the run started from (``dirty`` when tracked files
    differed from it), date, machine and its load (1-min average at start and end; other work
    shares this machine), wall time and the CPU time of this process and its children beside it
    (``cpu_seconds``: a loaded machine stretches the wall time, not the CPU time; it includes
    the CPU-bound load processes, ``load_processes``, a benchmark ran beside its work with
    ``--load``)."""
    commit, dirty = source or source_state()
    extra = {} if cpu_seconds is None else {"cpu_seconds": round(cpu_seconds, 1)}
    if load_processes:
        extra["load_processes"] = load_processes
    return {
        **extra,
        "benchmark": name,
        "commit": commit,
        "dirty": dirty,
        "date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S"),
        "load_1min_start": round(load_start, 2),
        "load_1min_end": round(os.getloadavg()[0], 2),
        "cpus": os.cpu_count(),
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "python": platform.python_version(),
        "quick": bool(quick),
        "seconds": round(seconds, 1),
    }


def _cpu_seconds() -> float:
    """User + system CPU time of this process and its waited-for children."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks", description=__doc__.splitlines()[0]
    )
    parser.add_argument(
        "names", nargs="*", help=f"benchmarks to run (default: all of {discover()})"
    )
    parser.add_argument(
        "--quick", action="store_true", help="smaller sizes, figures still meaningful"
    )
    parser.add_argument(
        "--smoke",
        action="store_true",
        help="each benchmark's smoke form (seconds; figures not meaningful), results to --out",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="where NAME.json and NAME.run.json go (default: benchmarks/results; with --smoke "
        "a new temporary folder)",
    )
    parser.add_argument(
        "--load",
        type=int,
        default=None,
        metavar="N",
        help="CPU-bound load processes a benchmark that takes them (daemon) runs beside its "
        "real-time part (default: the benchmark's own)",
    )
    parser.add_argument(
        "--variants",
        type=int,
        default=None,
        metavar="N",
        help="the first N variants of a benchmark that draws station variants "
        "(calibration_robustness)",
    )
    args = parser.parse_args(argv)
    names = args.names or discover()
    unknown = [n for n in names if n not in discover()]
    if unknown:
        parser.error(f"unknown benchmark(s) {unknown}; known: {discover()}")
    out_dir = args.out or (
        Path(tempfile.mkdtemp(prefix="bench-smoke-")) if args.smoke else HERE / "results"
    )
    if args.smoke and out_dir.resolve() == (HERE / "results").resolve():
        parser.error(
            "--smoke figures are not results: give --out a folder other than benchmarks/results"
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    for name in names:
        mod = importlib.import_module(f"benchmarks.bench_{name}")
        print(f"== {name}", flush=True)
        t0 = time.perf_counter()
        cpu0 = _cpu_seconds()
        load0 = os.getloadavg()[0]
        source = source_state()
        params = inspect.signature(mod.run).parameters
        kwargs: dict[str, object] = {} if args.load is None else {"load": args.load}
        if kwargs and "load" not in params:
            parser.error(f"benchmark {name!r} takes no --load")
        if args.variants is not None:
            if "variants" not in params:
                parser.error(f"benchmark {name!r} takes no --variants")
            kwargs["variants"] = args.variants
        if args.smoke:
            if "smoke" not in params:
                parser.error(f"benchmark {name!r} has no smoke form (run(smoke=True))")
            kwargs["smoke"] = True
        figures: list[Figure] = mod.run(quick=args.quick, **kwargs)
        for fig in figures:
            print(f"{fig.name}: {fig.value:.6g} {fig.unit}".rstrip(), flush=True)
        out = {fig.name: fig.value for fig in figures}
        (out_dir / f"{name}.json").write_text(json.dumps(out, indent=2, sort_keys=True) + "\n")
        load_n = int(next((f.value for f in figures if f.name == "load_processes"), 0))
        record = run_record(
            name,
            args.quick,
            load0,
            time.perf_counter() - t0,
            source,
            cpu_seconds=_cpu_seconds() - cpu0,
            load_processes=load_n,
        )
        if args.smoke:
            record["smoke"] = True
        (out_dir / f"{name}.run.json").write_text(json.dumps(record, indent=2) + "\n")
        print(
            f"({name}: {time.perf_counter() - t0:.1f} s, written to {out_dir / name}.json)",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
