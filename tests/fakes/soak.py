"""A bounded soak of the daemon on virtual time with random faults (issue 8, "done means").

:func:`run_soak` runs the real :class:`plantfuse_station.operation.daemon.Daemon` on a schedule (one
capture per slot) for ``captures`` captures, with the fault-injecting wrappers of
:mod:`tests.fakes.devices` in front of every device. Before each capture one fault from
:data:`FAULTS` (or none) is armed at random; after it the soak checks the *simulated world*
(lamps off, stage at rest) and reads the capture file back with the salvage reader, comparing
its lines with those the recorder had flushed (:class:`tests.fakes.flushes.FlushCounter`).
Captures go through the daemon's own job queue, retries and recording, so "the daemon goes on
with the next slot" is what is tested, not assumed.
"""

from __future__ import annotations

import asyncio
import builtins
import collections
import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .devices import wrap_station, world_is_safe
from .disk import DiskFullFile
from .flushes import FlushCounter

LINE = "/line_camera/line"


# name -> arm(devices, rng, disk) ; the disk control has .fill_after_lines
def _arm_disk(d, rng, disk):
    disk.fill_after_lines = rng.randint(5, 30)


FAULTS: dict[str, Callable[[dict, random.Random, Any], None]] = {
    "camera lines dropped": lambda d, rng, _: setattr(
        d["line_camera"], "drop_every", rng.randint(3, 12)
    ),
    "camera stalls mid-scan": lambda d, rng, _: setattr(
        d["line_camera"], "stall_after", rng.randint(5, 40)
    ),
    "camera saturates": lambda d, rng, _: setattr(
        d["line_camera"], "saturate_from", rng.randint(0, 40)
    ),
    "camera vanishes mid-scan": lambda d, rng, _: (
        setattr(d["line_camera"], "vanish_after", rng.randint(5, 40)),
        setattr(d["line_camera"], "vanish_s", 2.0),
    ),
    "depth frame timeout (once)": lambda d, rng, _: setattr(
        d["depth"], "no_frame", {d["depth"].calls}
    ),
    "depth no frame at all": lambda d, rng, _: setattr(
        d["depth"], "no_frame", set(range(d["depth"].calls, d["depth"].calls + 50))
    ),
    "depth all pixels invalid": lambda d, rng, _: setattr(
        d["depth"], "all_invalid", set(range(d["depth"].calls, d["depth"].calls + 50))
    ),
    "lamp fails to switch on (once)": lambda d, rng, _: setattr(
        _lamp(d, rng), "fail_on_attempts", 1
    ),
    "lamp fails to switch on": lambda d, rng, _: setattr(_lamp(d, rng), "fail_on", True),
    "lamp relay sticks on": lambda d, rng, _: setattr(
        _lamp(d, rng), "stuck_on_attempts", rng.randint(1, 3)
    ),
    "stage rejects move": lambda d, rng, _: setattr(d["stage"], "reject_moves", 1),
    "stage port vanishes briefly": lambda d, rng, _: (
        setattr(d["stage"], "vanish_after_polls", d["stage"].polls + rng.randint(3, 20)),
        setattr(d["stage"], "vanish_s", 0.5),
    ),
    "stage port vanishes": lambda d, rng, _: (
        setattr(d["stage"], "vanish_after_polls", d["stage"].polls + rng.randint(3, 20)),
        setattr(d["stage"], "vanish_s", 3.0),
    ),
    "disk fills up": _arm_disk,
}


def _when_scanning(d: dict, fn: Callable[[], None]) -> None:
    """Run ``fn`` once the stage cruises through the scan (the world's stage, not the driver)."""
    world = d["_world"]
    loop = asyncio.get_running_loop()

    async def watch() -> None:
        while abs(world.stage.velocity(loop.time())) < 10.0:
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.2)
        fn()

    d["_watch"] = loop.create_task(watch())


def _vanish_and_return(tap, after_s: float) -> None:
    tap.vanish()
    asyncio.get_running_loop().call_later(after_s, tap.come_back)


# byte-level faults on the serial line (tests/fakes/serial.py), armed mid-scan
SERIAL_FAULTS: dict[str, Callable[[dict, random.Random, Any], None]] = {
    "serial reply garbled": lambda d, rng, _: _when_scanning(
        d, lambda: d["_tap"].garble(1, to="host")
    ),
    "serial reply bytes dropped": lambda d, rng, _: _when_scanning(
        d, lambda: d["_tap"].drop(40, to="host")
    ),
    "serial reply delayed past timeout": lambda d, rng, _: _when_scanning(
        d, lambda: d["_tap"].delay(6.0)
    ),
    "serial port vanishes and comes back": lambda d, rng, _: _when_scanning(
        d, lambda: _vanish_and_return(d["_tap"], rng.uniform(0.3, 3.0))
    ),
}


def _lamp(d: dict, rng: random.Random):
    lamps = sorted(
        k for k in d if not k.startswith("_") and (k.startswith("lamp") or k.startswith("halogen"))
    )
    return d[rng.choice(lamps)]


@dataclass
class CaptureRecord:
    fault: str
    outcome: str
    reason: str
    lines_flushed: int
    lines_readable: int
    unsafe_after: list[str]
    retries: int
    retries_recovered: int
    fault_device: str = ""

    @property
    def lines_lost(self) -> int:
        return max(0, self.lines_flushed - self.lines_readable)


@dataclass
class SoakStats:
    captures: list[CaptureRecord] = field(default_factory=list)
    daemon: dict[str, int] = field(default_factory=dict)
    virtual_s: float = 0.0

    @property
    def completed(self) -> int:
        return sum(c.outcome == "completed" for c in self.captures)

    @property
    def faulted(self) -> int:
        return sum(c.outcome != "completed" for c in self.captures)

    @property
    def recovered(self) -> int:
        """Captures with a fault injected that still completed because a retry or reconnect
        worked (a saturated capture completes with a warning, but is not 'recovered')."""
        return sum(
            c.fault != "none" and c.outcome == "completed" and c.retries_recovered > 0
            for c in self.captures
        )

    @property
    def lines_lost(self) -> int:
        return sum(c.lines_lost for c in self.captures)

    @property
    def lamps_left_on(self) -> int:
        return sum(sum(u.startswith("lamp") for u in c.unsafe_after) for c in self.captures)

    @property
    def stage_left_moving(self) -> int:
        return sum(sum(u.startswith("stage") for u in c.unsafe_after) for c in self.captures)

    def summary(self) -> str:
        by = collections.Counter((c.fault, c.outcome) for c in self.captures)
        lines = [
            f"captures: {len(self.captures)}  completed: {self.completed}  faulted: {self.faulted}  "
            f"recovered: {self.recovered}  recorded lines lost: {self.lines_lost}  "
            f"lamps left on after a fault: {self.lamps_left_on}  stage left moving: {self.stage_left_moving}",
            f"daemon: {self.daemon}  virtual time: {self.virtual_s:.0f} s",
        ]
        for (fault, outcome), n in sorted(by.items()):
            lines.append(f"  {fault:32s} {outcome:11s} x{n}")
        return "\n".join(lines)


class _Disk:
    """The recorder's files, filling up after ``fill_after_lines`` flushed lines when armed."""

    def __init__(self) -> None:
        self.files: list[DiskFullFile] = []
        self.fill_after_lines: int | None = None

    def open(self, path, mode="r", *args, **kwargs):
        f = builtins.open(path, mode, *args, **kwargs)
        if "b" in mode and any(c in mode for c in "wxa"):
            f = DiskFullFile(f, 1 << 50)
            self.files.append(f)
        return f

    def on_flush(self, n_lines: int) -> None:
        if self.fill_after_lines is not None and n_lines >= self.fill_after_lines and self.files:
            f = self.files[-1]
            f.capacity = min(f.capacity, f.written + 2000)


def run_soak(
    config: Path,
    out_dir: Path,
    *,
    captures: int = 50,
    seed: int = 0,
    faults: dict | None = None,
    every_s: float = 60.0,
    serial: bool = False,
) -> SoakStats:
    """Run the daemon for ``captures`` captures with random faults; see the module docstring.

    Faults are drawn in rounds: each round is a random permutation of every fault plus one
    fault-free capture, so 50 captures meet each of the 14 faults three or four times.
    ``serial``: the config's stage is on the serial line (``serial: true``); a
    :class:`~tests.fakes.serial.SerialTap` goes between driver and controller and
    :data:`SERIAL_FAULTS` join the deck."""
    from drivers.sim.timeloop import run
    from plantfuse_station.operation import daemon as daemon_mod
    from plantfuse_station.acquisition import recorder as recorder_mod
    from plantfuse_station.config import load_station
    from plantfuse_station.recordings.salvage import McapFormatError, open_mcap
    from plantfuse_station.operation.scheduler import Schedule
    from plantfuse_station.acquisition.station import build_station

    faults = dict(FAULTS if faults is None else faults)
    if serial:
        faults.update(SERIAL_FAULTS)
    rng = random.Random(seed)
    deck: list[str] = []
    cfg = load_station(config)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stats = SoakStats()
    disk = _Disk()
    flushes = FlushCounter(on_flush=disk.on_flush)
    patched: list[tuple[Any, str, Any]] = []

    def patch(obj, name, value):
        patched.append((obj, name, getattr(obj, name, None)))
        setattr(obj, name, value)

    flushes.install(patch)
    patch(recorder_mod, "open", disk.open)
    orig_run_capture = daemon_mod.run_capture

    async def main() -> None:
        station = build_station(cfg)
        tap = None
        if serial:
            from .serial import tap_serial_stage

            tap = await tap_serial_stage(station)
        devs: dict[str, Any] = dict(wrap_station(station))
        devs["_world"], devs["_tap"] = station.world, tap
        schedule = Schedule.model_validate(
            {
                "timezone": "UTC",
                "overlap": "wait",
                "max_wait_s": 1e6,
                "retry": {"attempts": 1, "backoff_s": 5.0, "factor": 2.0, "max_backoff_s": 60.0},
                "entries": [{"name": "soak", "every": every_s, "plants": ["soak-plant"]}],
            }
        )

        async def faulty_run_capture(st, plant_id, out, **kw):
            if not deck:
                deck.extend(sorted(faults) + ["none"])
                rng.shuffle(deck)
            name = deck.pop()
            if name != "none":
                faults[name](devs, rng, disk)
            flushes.handled, flushes.flushed = 0, []
            try:
                result, fut = await orig_run_capture(st, plant_id, out, **kw)
            finally:
                unsafe = world_is_safe(station.world)
                watch = devs.pop("_watch", None)
                if watch is not None:
                    watch.cancel()
                if tap is not None:
                    tap.clear()
                    tap.come_back()
                for key, dev in devs.items():
                    if not key.startswith("_"):
                        dev.disarm()
                disk.fill_after_lines = None
                for f in disk.files:
                    f.capacity = 1 << 50
            o = result.outcome
            readable = 0
            if result.mcap_path is not None and result.mcap_path.exists():
                try:
                    with open_mcap(result.mcap_path) as src:
                        readable = sum(1 for _ in src.iter_messages(topics={LINE}))
                except McapFormatError:
                    readable = 0
            stats.captures.append(
                CaptureRecord(
                    name,
                    o.outcome,
                    o.reason,
                    flushes.lines_flushed,
                    readable,
                    unsafe,
                    getattr(o, "device_retries", 0),
                    getattr(o, "device_retries_recovered", 0),
                    fault_device=getattr(o, "fault_device", ""),
                )
            )
            return result, fut

        daemon_mod.run_capture = faulty_run_capture
        d = daemon_mod.Daemon(
            cfg,
            schedule,
            out_dir=out_dir,
            socket=out_dir / "ctl.sock",
            status=out_dir / "status.json",
            max_captures=captures,
            process=False,
            station=station,
        )
        t0 = asyncio.get_running_loop().time()
        await d.run()
        stats.virtual_s = asyncio.get_running_loop().time() - t0
        stats.daemon = dict(d.stats.__dict__)

    try:
        run(main())
    finally:
        daemon_mod.run_capture = orig_run_capture
        for obj, name, value in reversed(patched):
            if value is None and name == "open":
                delattr(obj, name)
            else:
                setattr(obj, name, value)
    return stats
