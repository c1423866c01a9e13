"""A simulated Zaber controller speaking Zaber ASCII on the master side of a pseudo-terminal.

The real driver (:class:`drivers.zaber.stage.ZaberLinearStage`) opens the slave side with
pyserial exactly as it opens ``/dev/ttyUSB0``, so every byte the tests exercise is the byte
code that talks to hardware. The controller runs in the event loop (``add_reader`` on the
master fd) and drives an :class:`~drivers.sim.mechanics.AxisMechanics` -- the world's stage,
so the line camera renders what the controller moved -- with loop time, virtual or real.

Like the firmware it rejects moves outside ``limit.min``/``limit.max`` (``RJ ... BADDATA``),
unknown commands (``BADCOMMAND``) and wrong axes (``BADAXIS``); ignores commands for other
device addresses (a daisy chain without that device); keeps warning flags (``WR`` until homed,
``NI`` when a move is interrupted) and answers ``warnings``. Serial timing is modelled: a
command is acted on once its bytes have crossed the line at the configured baud rate and the
reply takes its own transmission time, so a position's round trip is as long as on hardware.

Test hooks: :meth:`inject` (raw bytes to the driver), ``silent`` (stop answering),
:meth:`hang_up` (the port vanishes), :meth:`latch_fault` (e.g. ``FS``, a stall).
"""

from __future__ import annotations

import asyncio
import collections
import math
import os
import tty
from typing import Any

import numpy as np

from drivers.base import DEFAULT_TIMEOUT_S
from drivers.errors import ProtocolError
from drivers.zaber import protocol as zp
from drivers.zaber.stage import ZaberLinearStage, ZaberRotationStage

from .mechanics import AxisMechanics
from .timeloop import expect_io

_CLEARABLE = {"NI", "WL", "WM", "WV", "WT", "FS", "FT", "FE", "FQ", "NC", "ND"}
_PRIORITY = {"F": 0, "W": 1, "N": 2}


class SimZaberController:
    """One simulated single-axis Zaber device. ``units_per_microstep`` is mm (linear) or
    degrees (rotary) per microstep."""

    def __init__(
        self,
        mechanics: AxisMechanics,
        units_per_microstep: float,
        *,
        device: int = 1,
        axis: int = 1,
        baudrate: int = 115200,
        position_noise: float = 0.0,
        rng: np.random.Generator | None = None,
        reply_checksum: bool = True,
        firmware: str = "7.38",
        device_id: int = 50419,
        name: str = "sim-zaber",
        events: list[tuple[float, str]] | None = None,
    ) -> None:
        self.mech = mechanics
        self.upm = units_per_microstep
        self.device = device
        self.axis = axis
        self.baudrate = baudrate
        self.position_noise = position_noise
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.reply_checksum = reply_checksum
        self.firmware = firmware
        self.device_id = device_id
        self.name = name
        self.events = events  # the world's physical-event log (SimWorld.events), if given
        self.maxspeed = (
            mechanics.max_speed
        )  # units/s: the speed of move abs/rel without a per-move speed
        self.flags: set[str] = set() if mechanics.homed else {"WR"}
        self.alerts_enabled = False
        self.silent = False
        self.received: collections.deque[tuple[float, bytes]] = collections.deque(
            maxlen=10000
        )  # for tests
        self._master: int | None = None
        self._slave: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._rx = bytearray()
        self._line_free_at = 0.0
        self._handles: set[asyncio.TimerHandle] = set()
        self._alert_handle: asyncio.TimerHandle | None = None
        self.port: str | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> str:
        """Open the pseudo-terminal and start answering; returns the slave path for the driver."""
        if self._master is not None:
            assert self.port is not None
            return self.port
        self._loop = asyncio.get_running_loop()
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing: a serial line, not a terminal
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.port = os.ttyname(slave)
        self._loop.add_reader(master, self._on_readable)
        return self.port

    def close(self) -> None:
        """Stop answering and release the pty (idempotent)."""
        for h in self._handles:
            h.cancel()
        self._handles.clear()
        if self._alert_handle is not None:
            self._alert_handle.cancel()
            self._alert_handle = None
        if self._master is not None:
            if self._loop is not None and not self._loop.is_closed():
                self._loop.remove_reader(self._master)
            os.close(self._master)
            self._master = None
        if self._slave is not None:
            os.close(self._slave)
            self._slave = None

    def hang_up(self) -> None:
        """The port vanishes (cable pulled): the driver's next read or write fails."""
        self.close()

    # ------------------------------------------------------------------ test hooks
    def inject(self, data: bytes) -> None:
        """Write raw bytes to the driver, as line noise would."""
        assert self._master is not None
        os.write(self._master, data)
        expect_io(writer_fd=self._master)

    def latch_fault(self, flag: str) -> None:
        """Raise a warning flag; an ``F*`` flag also halts the axis, as a stall does."""
        assert self._loop is not None
        self.flags.add(flag)
        if flag.startswith("F"):
            self.mech.halt(self._loop.time())

    # ------------------------------------------------------------------ serial side
    def _tx_time(self, n_bytes: int) -> float:
        return n_bytes * 10.0 / self.baudrate  # 8N1: ten bit times per byte

    def _on_readable(self) -> None:
        assert self._master is not None and self._loop is not None
        try:
            chunk = os.read(self._master, 4096)
        except BlockingIOError:
            return
        except OSError:
            return  # no slave open at the moment; nothing to answer
        self._rx += chunk
        while True:
            idx = [i for i in (self._rx.find(b"\r"), self._rx.find(b"\n")) if i >= 0]
            if not idx:
                break
            i = min(idx)
            line = bytes(self._rx[:i])
            del self._rx[: i + 1]
            if not line.strip():
                continue
            now = self._loop.time()
            # the command is complete once its last byte has crossed the line
            when = max(now, self._line_free_at) + self._tx_time(len(line) + 1)
            self._line_free_at = when
            self._at(when, self._process, line)

    def _at(self, when: float, fn, *args) -> None:
        assert self._loop is not None
        handle: asyncio.TimerHandle

        def run() -> None:
            self._handles.discard(handle)
            fn(*args)

        handle = self._loop.call_at(when, run)
        self._handles.add(handle)

    def _send(self, data: bytes) -> None:
        if self._master is None:
            return
        try:
            os.write(self._master, data)
        except OSError:
            return  # the driver went away; a real device keeps talking to nobody
        expect_io(writer_fd=self._master)

    def _reply_later(self, data: bytes) -> None:
        assert self._loop is not None
        when = max(self._loop.time(), self._line_free_at) + self._tx_time(len(data))
        self._line_free_at = when
        self._at(when, self._send, data)

    # ------------------------------------------------------------------ firmware
    def _t(self) -> float:
        assert self._loop is not None
        return self._loop.time()

    def _top_flag(self) -> str:
        if not self.flags:
            return "--"
        return sorted(self.flags, key=lambda f: (_PRIORITY.get(f[0], 3), f))[0]

    def _process(self, line: bytes) -> None:
        self.received.append((self._t(), line))
        if self.silent:
            return
        try:
            cmd, _ = zp.parse_command(line, self.name)
        except ProtocolError:
            # a garbled command (bad checksum, non-ASCII): find its address to reject it
            try:
                cmd, _ = zp.parse_command(zp._split_checksum(line.strip())[0], self.name)
            except ProtocolError:
                return
            if cmd.device in (0, self.device):
                self._reply(cmd, zp.Flag.RJ, "BADDATA")
            return
        if cmd.device not in (0, self.device):
            return
        if cmd.axis not in (0, self.axis):
            self._reply(cmd, zp.Flag.RJ, "BADAXIS")
            return
        try:
            data = self._execute(cmd)
        except _Reject as r:
            self._reply(cmd, zp.Flag.RJ, r.reason)
            return
        self._reply(cmd, zp.Flag.OK, data)

    def _reply(self, cmd: zp.Command, flag: zp.Flag, data: Any) -> None:
        t = self._t()
        status = zp.Status.BUSY if self.mech.busy(t) else zp.Status.IDLE
        axis = cmd.axis if cmd.axis else 0
        self._reply_later(
            zp.format_reply(
                self.device,
                axis,
                cmd.message_id,
                flag,
                status,
                self._top_flag(),
                data,
                self.reply_checksum,
            )
        )

    def _execute(self, cmd: zp.Command) -> Any:
        t = self._t()
        words = cmd.text.split()
        if not words:
            return 0
        verb, args = words[0], words[1:]
        if verb == "home":
            self._interrupting(t)
            # homing runs at the maxspeed setting (standing in for limit.approach.maxspeed)
            self.mech.move_abs(t, self.mech.home_position, self.maxspeed)
            self.mech.homed = True
            self.flags.discard("WR")
            self._event(t, "home")
            self._schedule_alert()
            return 0
        if verb == "move":
            return self._move(t, args)
        if verb == "stop":
            self._interrupting(t)
            self.mech.stop(t)
            self._event(t, "stop")
            self._schedule_alert()
            return 0
        if verb == "estop":
            self._interrupting(t)
            self.mech.halt(t)
            self._event(t, "estop")
            return 0
        if verb == "get":
            return self._get(t, args)
        if verb == "set":
            return self._set(args)
        if verb == "warnings":
            listed = sorted(self.flags)
            if args == ["clear"]:
                self.flags -= _CLEARABLE
            elif args:
                raise _Reject("BADCOMMAND")
            return " ".join([f"{len(listed):02d}", *listed])
        raise _Reject("BADCOMMAND")

    def _event(self, t: float, what: str) -> None:
        if self.events is not None:
            self.events.append((t, f"{self.name} {what}"))

    def _interrupting(self, t: float) -> None:
        if self.mech.busy(t):
            self.flags.add("NI")

    def _ustep(self, tok: str) -> int:
        try:
            return int(tok)
        except ValueError:
            raise _Reject("BADDATA") from None

    def _limits(self) -> tuple[int, int]:
        return int(math.ceil(self.mech.low / self.upm - 1e-9)), int(
            math.floor(self.mech.high / self.upm + 1e-9)
        )

    def _move(self, t: float, args: list[str]) -> int:
        if not args:
            raise _Reject("BADCOMMAND")
        kind, rest = args[0], args[1:]
        if "FD" in self.flags:
            raise _Reject("DRIVERDISABLED")
        if kind == "vel":
            if len(rest) != 1:
                raise _Reject("BADDATA")
            v = zp.data_to_speed(self._ustep(rest[0])) * self.upm
            if abs(v) > self.mech.max_speed * (1 + 1e-6):
                raise _Reject("BADDATA")
            self._interrupting(t)
            self.mech.move_vel(t, v)
            self._event(t, f"move_at {v:.3f}")
            self._schedule_alert()
            return 0
        if kind not in ("abs", "rel") or not 1 <= len(rest) <= 3:
            raise _Reject("BADCOMMAND")
        value = self._ustep(rest[0])
        target = value if kind == "abs" else int(round(self.mech.position(t) / self.upm)) + value
        lo, hi = self._limits()
        if not lo <= target <= hi:
            raise _Reject("BADDATA")
        speed = self.maxspeed
        accel = self.mech.accel
        if len(rest) >= 2:
            speed = zp.data_to_speed(self._ustep(rest[1])) * self.upm
            if not 0 < speed <= self.mech.max_speed * (1 + 1e-6):
                raise _Reject("BADDATA")
        if len(rest) == 3:
            accel = zp.data_to_accel(self._ustep(rest[2])) * self.upm
            if accel <= 0:
                raise _Reject("BADDATA")
        self._interrupting(t)
        saved = self.mech.accel
        self.mech.accel = accel
        try:
            self.mech.move_abs(
                t,
                min(max(target * self.upm, self.mech.low), self.mech.high),
                min(speed, self.mech.max_speed),
                ripple=True,
            )
        finally:
            self.mech.accel = saved
        self._event(t, f"move_to {target * self.upm:.3f}")
        self._schedule_alert()
        return 0

    def _get(self, t: float, args: list[str]) -> Any:
        if len(args) != 1:
            raise _Reject("BADCOMMAND")
        key = args[0]
        if key == "pos":
            x = self.mech.reported(t)  # the encoder's count (drivers/sim/mechanics.py)
            if self.position_noise:
                x += float(self.rng.normal(0.0, self.position_noise))
            return int(round(x / self.upm))
        if key == "maxspeed":
            return zp.speed_to_data(self.maxspeed / self.upm)
        if key == "accel":
            return zp.accel_to_data(self.mech.accel / self.upm)
        if key == "limit.min":
            return self._limits()[0]
        if key == "limit.max":
            return self._limits()[1]
        if key == "version":
            return self.firmware
        if key == "deviceid":
            return self.device_id
        if key == "comm.alert":
            return int(self.alerts_enabled)
        raise _Reject("BADCOMMAND")

    def _set(self, args: list[str]) -> int:
        if len(args) != 2:
            raise _Reject("BADCOMMAND")
        key, tok = args
        if key == "maxspeed":
            v = zp.data_to_speed(self._ustep(tok)) * self.upm
            if not 0 < v <= self.mech.max_speed * (1 + 1e-6):
                raise _Reject("BADDATA")
            self.maxspeed = min(v, self.mech.max_speed)
            return 0
        if key == "accel":
            a = zp.data_to_accel(self._ustep(tok)) * self.upm
            if a <= 0:
                raise _Reject("BADDATA")
            self.mech.accel = a
            return 0
        if key == "comm.alert":
            if tok not in ("0", "1"):
                raise _Reject("BADDATA")
            self.alerts_enabled = tok == "1"
            return 0
        raise _Reject("BADCOMMAND")

    def _schedule_alert(self) -> None:
        """With ``comm.alert 1`` the device announces the end of a move with ``!dd a IDLE WW``."""
        if not self.alerts_enabled or self._loop is None:
            return
        if self._alert_handle is not None:
            self._alert_handle.cancel()
        idle_at = self.mech.idle_at()
        if math.isinf(idle_at):
            return

        def fire() -> None:
            self._alert_handle = None
            if not self.mech.busy(self._t()):
                self._reply_later(
                    zp.format_alert(self.device, self.axis, zp.Status.IDLE, self._top_flag())
                )

        self._alert_handle = self._loop.call_at(idle_at, fire)


class _Reject(Exception):
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def announce_writes(device: Any) -> Any:
    """Wire a real Zaber driver (its ``transport``) to a controller on the same virtual-time
    loop: after each write the loop waits for the bytes in flight before its clock jumps
    (:func:`drivers.sim.timeloop.expect_io`). Returns ``device``."""
    device.transport.after_write = lambda fd: expect_io(writer_fd=fd)
    return device


class _OnSimulatedPort:
    """Connect a real Zaber driver to the pty of its :class:`SimZaberController`, started on
    :meth:`connect`. Whoever built the pair closes the controller (the Station does, through
    its closers)."""

    controller: SimZaberController

    async def connect(self, timeout: float = DEFAULT_TIMEOUT_S) -> None:
        port = self.controller.start()
        self.port = self.transport.port = port  # type: ignore[attr-defined]
        await super().connect(timeout)  # type: ignore[misc]

    async def describe(self) -> dict[str, Any]:
        return {
            **await super().describe(),  # type: ignore[misc]
            "controller": "simulated Zaber controller (pseudo-terminal)",
        }


class SimSerialZaberStage(_OnSimulatedPort, ZaberLinearStage):
    """The real :class:`ZaberLinearStage` on a simulated controller's pty, so the simulated
    station exercises the real serial driver."""

    def __init__(self, name: str, controller: SimZaberController, **kwargs: Any) -> None:
        super().__init__(
            name,
            "(pty opened on connect)",
            device=controller.device,
            axis=controller.axis,
            mm_per_microstep=controller.upm,
            **kwargs,
        )
        self.controller = controller
        announce_writes(self)


class SimSerialZaberRotation(_OnSimulatedPort, ZaberRotationStage):
    """The real :class:`ZaberRotationStage` (degrees) on a simulated controller's pty: the
    snapshot station's holder turned by the bytes a Zaber rotary stage would get."""

    def __init__(self, name: str, controller: SimZaberController, **kwargs: Any) -> None:
        super().__init__(
            name,
            "(pty opened on connect)",
            device=controller.device,
            axis=controller.axis,
            deg_per_microstep=controller.upm,
            **kwargs,
        )
        self.controller = controller
        announce_writes(self)
