"""Time per capture phase, measured from outside the capture sequence.

:func:`timed_phases` wraps the phase functions the capture sequence and the plans call
(preflight, header, positioning, lamp warm-up, dark check and dark lines, depth, fly scan,
return, finish) for the length of a ``with`` block, and adds up each phase's wall time and the
process's CPU time (all threads: the recorder's writer thread and the sim devices' render
threads run during a phase too) over its calls. Nothing in the capture code changes; the
wrappers are removed on exit.
"""

from __future__ import annotations

import contextlib
import functools
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

from plantfuse_station.acquisition import sequence
from plantfuse_station.acquisition.phases import dark, depth, flyscan, lamps, views

# (module, attribute, phase name): the names as the callers look them up
PHASES = [
    (sequence, "preflight", "preflight"),
    (sequence, "write_header", "header"),
    (sequence, "go_to_position", "positioning"),
    (lamps, "warm_up", "lamps"),
    (dark, "check_line_dark", "dark_check"),
    (depth, "depth_at_rest", "depth"),
    (flyscan, "fly_scan", "scan"),
    (flyscan, "return_stage", "return"),
    (dark, "line_dark_reference", "dark_lines"),
    (dark, "snapshot_dark", "dark_frames"),
    (views, "record_view", "views"),
    (sequence, "finish", "finish"),
]


@dataclass
class PhaseTimes:
    wall_s: dict[str, float] = field(default_factory=dict)
    cpu_s: dict[str, float] = field(default_factory=dict)
    calls: dict[str, int] = field(default_factory=dict)

    def add(self, name: str, wall: float, cpu: float) -> None:
        self.wall_s[name] = self.wall_s.get(name, 0.0) + wall
        self.cpu_s[name] = self.cpu_s.get(name, 0.0) + cpu
        self.calls[name] = self.calls.get(name, 0) + 1


def _timed(fn, name: str, times: PhaseTimes):
    @functools.wraps(fn)
    async def wrapper(*args, **kwargs):
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            return await fn(*args, **kwargs)
        finally:
            times.add(name, time.perf_counter() - t0, time.process_time() - c0)

    return wrapper


@contextlib.contextmanager
def timed_phases() -> Iterator[PhaseTimes]:
    """Time the capture phases of every capture run inside the block (see module docstring)."""
    times = PhaseTimes()
    saved = [(mod, attr, getattr(mod, attr)) for mod, attr, _ in PHASES]
    try:
        for (mod, attr, name), (_, _, fn) in zip(PHASES, saved):
            setattr(mod, attr, _timed(fn, name, times))
        yield times
    finally:
        for mod, attr, fn in saved:
            setattr(mod, attr, fn)
