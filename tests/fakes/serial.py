"""A byte-level man in the middle on a serial line: faults between a driver and its controller.

:class:`SerialTap` opens the controller's pseudo-terminal (e.g. the slave path of
:class:`drivers.sim.zaber_controller.SimZaberController`) and offers the driver a pty of its
own, behind a stable symlink (:attr:`SerialTap.port`), the way udev gives a USB adapter a
stable ``/dev/serial/by-id/...`` name. Bytes are copied both ways on the event loop, except
where a fault is armed:

* ``drop(n, to)``      -- the next ``n`` bytes travelling ``to`` ("device" or "host") vanish;
* ``garble(n, to)``    -- the next ``n`` bytes get a bit flipped (``mask``); line ends are
  spared, so the garbled line still arrives (a lost terminator is a ``drop``);
* ``delay(s, to)``     -- bytes travelling ``to`` are held for ``s`` seconds (past a timeout);
* ``vanish()`` / ``come_back()`` -- the adapter disappears (both pty ends closed, symlink
  removed: the driver's reads fail with EIO/EOF) and re-enumerates (a new pty behind the same
  symlink, so the driver's ``reconnect`` finds it again).

Works on real time and on the virtual-time loop (after forwarding it tells the loop that bytes
are in flight, like the serial transport does, so virtual time does not jump past them).
"""

from __future__ import annotations

import asyncio
import os
import tempfile
import tty
from pathlib import Path


def _expect_io(fd: int) -> None:
    try:
        from drivers.sim.timeloop import expect_io
    except ImportError:  # an older loop without it: nothing to tell
        return
    expect_io(writer_fd=fd)


class SerialTap:
    def __init__(self, upstream: str, link_dir: str | None = None) -> None:
        self.upstream = upstream
        self._own_dir = link_dir is None
        self._dir = Path(link_dir or tempfile.mkdtemp(prefix="serialtap-"))
        self.port = str(self._dir / "ttyTAP0")
        self._up: int | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._faults = {
            "device": {"drop": 0, "garble": 0, "delay": 0.0},
            "host": {"drop": 0, "garble": 0, "delay": 0.0},
        }
        self.mask = 0x04
        self.bytes = {"device": 0, "host": 0}
        self.dropped = {"device": 0, "host": 0}
        self.garbled = {"device": 0, "host": 0}

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> str:
        """Open both sides; returns the driver's port (the stable symlink)."""
        self._loop = asyncio.get_running_loop()
        if self._up is None:
            self._up = os.open(self.upstream, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
            tty.setraw(self._up)
            self._loop.add_reader(self._up, self._pump, self._up, "host")
        self._open_host_side()
        return self.port

    def _open_host_side(self) -> None:
        assert self._loop is not None
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        tmp = self._dir / "ttyTAP0.new"
        if tmp.exists() or tmp.is_symlink():
            tmp.unlink()
        tmp.symlink_to(os.ttyname(slave))
        tmp.replace(self.port)
        self._loop.add_reader(master, self._pump, master, "device")

    def vanish(self) -> None:
        """The adapter is unplugged: the driver's port fails, the path disappears."""
        if self._master is not None and self._loop is not None:
            self._loop.remove_reader(self._master)
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None
        try:
            os.unlink(self.port)
        except FileNotFoundError:
            pass

    def come_back(self) -> None:
        """The adapter re-enumerates under the same name (a new pty behind the symlink)."""
        if self._master is None:
            self._open_host_side()

    def close(self) -> None:
        self.vanish()
        if self._up is not None:
            if self._loop is not None and not self._loop.is_closed():
                self._loop.remove_reader(self._up)
            os.close(self._up)
            self._up = None
        if self._own_dir:
            for p in self._dir.iterdir():
                p.unlink()
            self._dir.rmdir()
            self._own_dir = False

    # ---------------------------------------------------------------- faults
    def drop(self, n: int, to: str = "host") -> None:
        self._faults[to]["drop"] += n

    def garble(self, n: int = 1, to: str = "host") -> None:
        self._faults[to]["garble"] += n

    def delay(self, seconds: float, to: str = "host") -> None:
        self._faults[to]["delay"] = seconds

    def clear(self) -> None:
        for f in self._faults.values():
            f.update(drop=0, garble=0, delay=0.0)

    # ---------------------------------------------------------------- copying
    def _pump(self, fd: int, to: str) -> None:
        try:
            data = os.read(fd, 4096)
        except BlockingIOError:
            return
        except OSError:
            return  # the other end is closed for now (driver not connected)
        if not data:
            return
        f = self._faults[to]
        out = bytearray()
        for b in data:
            if f["drop"] > 0:
                f["drop"] -= 1
                self.dropped[to] += 1
                continue
            if f["garble"] > 0 and b not in (0x0A, 0x0D):
                f["garble"] -= 1
                self.garbled[to] += 1
                b ^= self.mask
            out.append(b)
        if not out:
            return
        if f["delay"] > 0:
            assert self._loop is not None
            self._loop.call_later(f["delay"], self._send, bytes(out), to)
        else:
            self._send(bytes(out), to)

    def _send(self, data: bytes, to: str) -> None:
        fd = self._up if to == "device" else self._master
        if fd is None:
            return  # unplugged meanwhile: the bytes are lost, as on a real cable
        try:
            os.write(fd, data)
        except OSError:
            return
        self.bytes[to] += len(data)
        _expect_io(fd)


async def tap_serial_stage(station) -> SerialTap:
    """Put a :class:`SerialTap` between a simulated station's serial stage (the real Zaber
    driver talking to :class:`~drivers.sim.zaber_controller.SimZaberController`) and its
    controller: a fresh :class:`~drivers.zaber.stage.ZaberLinearStage` on the tap's port takes
    the driver's place (behind the station's retry proxy). Call on the running loop, before
    ``station.connect()``; the station closes the tap."""
    from drivers.sim.zaber_controller import announce_writes
    from drivers.zaber.stage import ZaberLinearStage
    from plantfuse_station.acquisition.retry import _Retrying

    holder = station.stage
    parent = None
    while isinstance(holder, _Retrying):
        parent, holder = holder, holder.inner
    ctl = holder.controller  # SimSerialZaberStage
    tap = SerialTap(ctl.start())
    stage = ZaberLinearStage(
        holder.name,
        tap.start(),
        mm_per_microstep=holder.mm_per_microstep,
        travel_mm=holder.travel_mm,
        max_speed_mm_s=holder.max_speed_mm_s,
        accel_mm_s2=holder.accel_mm_s2,
        timeout_s=holder.io_timeout_s,
    )
    announce_writes(stage)  # same-loop peer: hold the clock for bytes in flight
    if parent is None:
        station.stage = stage
    else:
        parent.inner = stage
    station._closers.insert(0, tap.close)
    return tap
