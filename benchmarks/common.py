"""Helpers shared by the benchmarks."""

from __future__ import annotations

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
