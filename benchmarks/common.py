"""Helpers shared by the benchmarks."""

from __future__ import annotations

from pathlib import Path

import os
import time
from dataclasses import dataclass
from typing import Callable


@dataclass(frozen=True)
class Figure:
    name: str
    value: float
    unit: str = ""


def best_of(fn: Callable[[], object], repeat: int = 3) -> float:
    """Fastest wall time (s) of ``repeat`` calls: the least disturbed by a noisy machine."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def cpu_seconds() -> float:
    """CPU time (user + system) of this process and its waited-for children so far: the figure
    to put beside a wall-clock timing, which a loaded machine stretches and this does not."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def best_of_cpu(fn: Callable[[], object], repeat: int = 3) -> tuple[float, float]:
    """(wall, CPU) seconds of the fastest of ``repeat`` calls (:func:`best_of`, with the CPU time
    of that same call from :func:`cpu_seconds`: threads included, so CPU may exceed wall)."""
    best = (float("inf"), float("nan"))
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), cpu_seconds()
        fn()
        wall, cpu = time.perf_counter() - t0, cpu_seconds() - c0
        if wall < best[0]:
            best = (wall, cpu)
    return best


def result_and_work_folders(
    smoke: bool, results_dir: Path | None, default: Path, keep_env: str, prefix: str
) -> tuple[Path, Path]:
    """Where a benchmark writes its results (a fresh temporary folder for the smoke form unless
    ``results_dir`` is given: never over the committed results) and its scratch work (the folder
    named by the environment variable ``keep_env`` when set, to keep it, else a temporary one)."""
    import os
    import tempfile

    if smoke and results_dir is None:
        results_dir = Path(tempfile.mkdtemp(prefix=f"{prefix}-smoke-"))
    results = Path(results_dir) if results_dir is not None else default
    results.mkdir(parents=True, exist_ok=True)
    keep = os.environ.get(keep_env)
    work = Path(keep) if keep else Path(tempfile.mkdtemp(prefix=f"plantfuse-{prefix}-"))
    return results, work
