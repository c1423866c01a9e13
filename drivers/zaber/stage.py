"""Zaber stages (linear and rotary) over the Zaber ASCII protocol.

:class:`ZaberAxis` is the request/reply engine for one axis of one device on a serial line:
it numbers its commands with message ids, checks every reply against its command, keeps
alerts and info lines apart, retries a query that met a garbled reply (only queries and
commands that are safe to repeat), and turns rejections and fault flags into
:class:`drivers.errors.DeviceFault` naming the device and the reason.

:class:`ZaberLinearStage` and :class:`ZaberRotationStage` put the base interfaces on top, in
mm or degrees (``mm_per_microstep`` / ``deg_per_microstep`` from the station config).
"""

from __future__ import annotations

import asyncio
import collections
from typing import Any

from drivers.base import DEFAULT_TIMEOUT_S, DeviceHealth, LinearStage, RotationStage
from drivers.clock import now_ns
from drivers.errors import DeviceDisconnected, DeviceFault, DeviceTimeout, ProtocolError

from . import protocol as zp
from .transport import SerialLineTransport

#: Commands whose repetition does no harm (Zaber's "safe to retry"); ``move rel`` and
#: ``warnings clear`` (which would lose flags raised in between) are not.
_RETRY_SAFE = ("get", "warnings", "stop", "estop", "home", "move abs", "move vel", "set")


def _retry_safe(text: str) -> bool:
    if text == "":
        return True
    if text.startswith("warnings clear"):
        return False
    return any(text == p or text.startswith(p + " ") for p in _RETRY_SAFE)


def position_latch_s(
    round_trip_s: float, command_bytes: int, reply_bytes: int, baudrate: int
) -> float:
    """When, after the command's first byte left the host, a Zaber controller read the position
    it replies with: the command's wire time plus half of what the round trip spent off the
    wire. A round trip shorter than the two lines' wire times is a link faster than its nominal
    baud rate (a USB-native controller, a bare pseudo-terminal): then the middle of it."""
    byte_s = 10.0 / baudrate
    t_cmd, t_reply = command_bytes * byte_s, reply_bytes * byte_s
    off_wire = round_trip_s - t_cmd - t_reply
    if off_wire < -byte_s:  # a byte's time of slack for clock rounding
        return round_trip_s / 2.0
    return t_cmd + max(off_wire, 0.0) / 2.0


class ZaberAxis:
    """Request/reply on one device axis. ``checksum``: send LRC checksums (replies are
    verified whenever they carry one; ``require_reply_checksum`` rejects replies without)."""

    def __init__(
        self,
        name: str,
        transport: SerialLineTransport,
        device: int = 1,
        axis: int = 1,
        checksum: bool = True,
        require_reply_checksum: bool = False,
        retries: int = 1,
    ) -> None:
        self.name = name
        self.transport = transport
        self.device = device
        self.axis = axis
        self.checksum = checksum
        self.require_reply_checksum = require_reply_checksum
        self.retries = retries
        self._next_id = 0
        self._abandoned: set[int] = set()
        self._lock = asyncio.Lock()
        self.alerts: collections.deque[zp.Alert] = collections.deque(maxlen=1000)
        self.protocol_errors = 0
        self.last_warning = "--"
        self.last_round_trip_s = 0.0
        self.last_wire_bytes = (0, 0)  # the last exchange's (command, reply) line lengths

    def _take_id(self) -> int:
        mid = self._next_id
        self._next_id = (self._next_id + 1) % (zp.MAX_MESSAGE_ID + 1)
        self._abandoned.discard(mid)
        return mid

    async def request(
        self, text: str, timeout: float = DEFAULT_TIMEOUT_S
    ) -> tuple[zp.Reply, float, float]:
        """Send ``text`` and return the reply with the loop times just before the write and
        just after the reply arrived. Rejections are returned, not raised (see :meth:`ok`)."""
        attempts = 1 + (self.retries if _retry_safe(text) else 0)
        async with self._lock:
            for attempt in range(attempts):
                try:
                    return await self._exchange(text, timeout)
                except ProtocolError:
                    self.protocol_errors += 1
                    self.transport.discard_input()
                    if attempt == attempts - 1:
                        raise
        raise AssertionError("unreachable")

    async def _exchange(self, text: str, timeout: float) -> tuple[zp.Reply, float, float]:
        loop = asyncio.get_running_loop()
        cmd = zp.Command(self.device, self.axis, text, self._take_id())
        t_send = loop.time()
        deadline = t_send + timeout
        try:
            sent = cmd.encode(self.checksum)
            await self.transport.write(sent, timeout)
            while True:
                remaining = deadline - loop.time()
                if remaining <= 0:
                    raise DeviceTimeout(
                        self.name, f"no reply to {text or 'status'!r} within {timeout:.3f} s"
                    )
                try:
                    line = await self.transport.read_line(remaining)
                except DeviceTimeout as e:
                    raise DeviceTimeout(
                        self.name,
                        f"no reply to {text or 'status'!r} from device {self.device} "
                        f"axis {self.axis} within {timeout:.3f} s",
                    ) from e
                msg = zp.parse_message(line, self.name, self.require_reply_checksum)
                if isinstance(msg, zp.Alert):
                    self.alerts.append(msg)
                    continue
                if isinstance(msg, zp.Info):
                    continue  # info lines (e.g. after `help`) carry nothing this driver needs
                if msg.message_id in self._abandoned and msg.message_id != cmd.message_id:
                    continue  # late reply to a request that already timed out
                zp.check_reply(msg, cmd, self.name)
                t_recv = loop.time()
                self.last_round_trip_s = t_recv - t_send
                self.last_wire_bytes = (len(sent), len(line) + 2)  # the reply ends in CR LF
                self.last_warning = msg.warning
                return msg, t_send, t_recv
        except (DeviceTimeout, ProtocolError, asyncio.CancelledError):
            assert cmd.message_id is not None
            self._abandoned.add(cmd.message_id)  # its reply, if it comes, is stale
            raise

    async def ok(
        self, text: str, timeout: float = DEFAULT_TIMEOUT_S, faults: bool = True
    ) -> zp.Reply:
        """Send ``text``; raise :class:`DeviceFault` if it is rejected or (``faults``) the
        reply carries a fault flag (F*: stall, encoder error, driver disabled, ...)."""
        reply, _, _ = await self.request(text, timeout)
        if not reply.ok:
            raise DeviceFault(
                self.name,
                f"device {self.device} axis {self.axis} rejected "
                f"{text or 'status'!r}: {reply.rejection_text()}",
            )
        if faults and reply.fault:
            raise DeviceFault(
                self.name,
                f"device {self.device} axis {self.axis} reports fault "
                f"{zp.describe_flag(reply.fault)} after {text or 'status'!r}",
            )
        return reply

    async def get_int(self, setting: str, timeout: float = DEFAULT_TIMEOUT_S) -> int:
        return (await self.ok(f"get {setting}", timeout)).int_value(self.name)

    async def get_float(self, setting: str, timeout: float = DEFAULT_TIMEOUT_S) -> float:
        return (await self.ok(f"get {setting}", timeout)).float_value(self.name)

    async def warnings(self, clear: bool = False, timeout: float = DEFAULT_TIMEOUT_S) -> list[str]:
        reply, _, _ = await self.request("warnings clear" if clear else "warnings", timeout)
        if not reply.ok:
            raise DeviceFault(self.name, f"warnings query rejected: {reply.rejection_text()}")
        return zp.parse_warnings(reply, self.name)

    async def busy(self, timeout: float = DEFAULT_TIMEOUT_S) -> bool:
        return (await self.ok("", timeout)).busy

    async def wait_idle(self, timeout: float, poll_s: float = 0.02, what: str = "move") -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while True:
            if not await self.busy(min(DEFAULT_TIMEOUT_S, max(0.05, deadline - loop.time()))):
                return
            if loop.time() >= deadline:
                raise DeviceTimeout(self.name, f"{what} still running after {timeout:.1f} s")
            await asyncio.sleep(poll_s)

    async def position(self, timeout: float = DEFAULT_TIMEOUT_S) -> tuple[int, int]:
        """Position (microsteps) and the host time (ns) it was valid, without a device clock.

        The controller reads its position once the command's last byte has arrived and then
        sends the reply; the two lines take their own time on the wire (ten bit times a byte,
        8N1), and the reply is the longer one (``@01 1 12 OK BUSY -- 123456`` against
        ``/1 1 12 get pos``). The rest of the round trip (driver, USB, scheduling) is taken to
        be the same both ways. The plain middle of the round trip would be late by half the
        difference of the two wire times: 0.56 ms at 115200 baud, 0.024 mm at 42.5 mm/s, the
        same sign on every line of a scan."""
        reply, t_send, t_recv = await self.request("get pos", timeout)
        if not reply.ok:
            raise DeviceFault(self.name, f"get pos rejected: {reply.rejection_text()}")
        t_valid = t_send + position_latch_s(
            t_recv - t_send, *self.last_wire_bytes, self.transport.baudrate
        )
        now = asyncio.get_running_loop().time()
        return reply.int_value(self.name), now_ns() - int(round((now - t_valid) * 1e9))


class _ZaberDevice:
    """Connection handling shared by the linear and rotary drivers."""

    name: str

    def _init_axis(
        self,
        name: str,
        port: str,
        baudrate: int,
        device: int,
        axis: int,
        timeout_s: float,
        checksum: bool,
    ) -> None:
        self.port = port
        self.transport = SerialLineTransport(name, port, baudrate)
        self.axis = ZaberAxis(name, self.transport, device, axis, checksum=checksum)
        self.io_timeout_s = timeout_s
        self.info: dict[str, Any] = {}
        self._connected = False

    def _require(self) -> None:
        if not self._connected:
            raise DeviceDisconnected(self.name, "not connected")

    async def _open(self, timeout: float) -> None:
        await self.transport.open(timeout)
        self.transport.discard_input()
        try:
            # the first exchange proves a device answers at this address and axis
            await self.axis.ok("", min(timeout, self.io_timeout_s))
            self.info["firmware"] = (await self.axis.ok("get version", self.io_timeout_s)).data
            self.info["device_id"] = (await self.axis.ok("get deviceid", self.io_timeout_s)).data
            self.info["limit_min_ustep"] = await self.axis.get_int("limit.min", self.io_timeout_s)
            self.info["limit_max_ustep"] = await self.axis.get_int("limit.max", self.io_timeout_s)
            self.info["warnings"] = await self.axis.warnings(timeout=self.io_timeout_s)
        except BaseException:
            await self.transport.close()
            raise
        self._connected = True

    async def close(self) -> None:
        self._connected = False
        await self.transport.close()

    async def reconnect(self, timeout: float = DEFAULT_TIMEOUT_S) -> None:
        """Re-open the port after a :class:`DeviceDisconnected` (the controller keeps its
        position across a cable glitch; a power cycle shows up as the WR flag)."""
        self._connected = False
        await self.transport.close()
        await self.connect(timeout)  # type: ignore[attr-defined]

    async def health(self) -> DeviceHealth:
        try:
            flags = await self.axis.warnings(timeout=self.io_timeout_s)
        except Exception as e:  # noqa: BLE001 - health reports, never raises
            return DeviceHealth(False, f"{e}")
        faults = [f for f in flags if zp.flag_severity(f) == "fault"]
        return DeviceHealth(
            not faults,
            ", ".join(zp.describe_flag(f) for f in flags),
            {
                "warnings": flags,
                "protocol_errors": self.axis.protocol_errors,
                "round_trip_s": self.axis.last_round_trip_s,
            },
        )

    async def _move_and_wait(self, text: str, wait: bool, timeout: float, what: str) -> None:
        self._require()
        await self.axis.ok(text, self.io_timeout_s)
        if wait:
            # every poll checks the fault flag, so a move that ends in a stall is reported
            await self.axis.wait_idle(timeout, what=what)

    async def _stop(self, timeout: float) -> None:
        if not self.transport.is_open:
            return  # nothing can be commanded; the controller keeps its own limits
        await self.axis.ok("stop", timeout, faults=False)  # stopping must work on a faulted axis

    async def estop(self, timeout: float = DEFAULT_TIMEOUT_S) -> None:
        """Emergency stop: halt without the deceleration ramp."""
        self._require()
        await self.axis.ok("estop", timeout, faults=False)


class ZaberLinearStage(_ZaberDevice, LinearStage):
    """A Zaber linear stage (or a linear axis of a Zaber controller) in mm."""

    def __init__(
        self,
        name: str,
        port: str,
        *,
        baudrate: int = 115200,
        device: int = 1,
        axis: int = 1,
        mm_per_microstep: float = 0.000047625,
        travel_mm: tuple[float, float] = (0.0, 300.0),
        max_speed_mm_s: float = 50.0,
        accel_mm_s2: float = 200.0,
        timeout_s: float = 5.0,
        checksum: bool = True,
    ) -> None:
        LinearStage.__init__(self, name)
        self._init_axis(name, port, baudrate, device, axis, timeout_s, checksum)
        self.mm_per_microstep = mm_per_microstep
        self.travel_mm = tuple(travel_mm)  # type: ignore[assignment]
        self.max_speed_mm_s = max_speed_mm_s
        self.accel_mm_s2 = accel_mm_s2

    @classmethod
    def from_config(cls, name: str, cfg) -> ZaberLinearStage:  # cfg: ZaberStageConfig
        return cls(
            name,
            cfg.port,
            baudrate=cfg.baudrate,
            device=cfg.device_address,
            axis=cfg.axis,
            mm_per_microstep=cfg.mm_per_microstep,
            travel_mm=cfg.travel_mm,
            max_speed_mm_s=cfg.max_speed_mm_s,
            accel_mm_s2=cfg.accel_mm_s2,
            timeout_s=cfg.timeout_s,
        )

    # ------------------------------------------------------------------ units
    def to_ustep(self, mm: float) -> int:
        return int(round(mm / self.mm_per_microstep))

    def to_mm(self, ustep: float) -> float:
        return ustep * self.mm_per_microstep

    def speed_data(self, mm_s: float) -> int:
        return zp.speed_to_data(mm_s / self.mm_per_microstep)

    def accel_data(self, mm_s2: float) -> int:
        return zp.accel_to_data(mm_s2 / self.mm_per_microstep)

    # ------------------------------------------------------------------ lifecycle
    async def connect(self, timeout: float = DEFAULT_TIMEOUT_S) -> None:
        await self._open(timeout)
        try:
            # the station's speed and acceleration limits become the controller's (written only
            # when they differ: the settings live in the controller's non-volatile memory)
            for setting, value in (
                ("maxspeed", self.speed_data(self.max_speed_mm_s)),
                ("accel", self.accel_data(self.accel_mm_s2)),
            ):
                if await self.axis.get_int(setting, self.io_timeout_s) != value:
                    await self.axis.ok(f"set {setting} {value}", self.io_timeout_s)
            lo, hi = (
                self.to_mm(self.info["limit_min_ustep"]),
                self.to_mm(self.info["limit_max_ustep"]),
            )
        except BaseException:
            await self.close()
            raise
        tol = self.mm_per_microstep  # the travel ends need not fall on whole microsteps
        if self.travel_mm[0] < lo - tol or self.travel_mm[1] > hi + tol:
            await self.close()
            raise DeviceFault(
                self.name,
                f"configured travel {list(self.travel_mm)} mm exceeds the controller's "
                f"limits [{lo:.4f}, {hi:.4f}] mm",
            )

    async def describe(self) -> dict[str, Any]:
        return {
            "model": "Zaber ASCII linear stage",
            "port": self.port,
            "device_address": self.axis.device,
            "axis": self.axis.axis,
            "mm_per_microstep": self.mm_per_microstep,
            "travel_mm": list(self.travel_mm),
            "max_speed_mm_s": self.max_speed_mm_s,
            "accel_mm_s2": self.accel_mm_s2,
            **{k: v for k, v in self.info.items() if k != "warnings"},
        }

    # ------------------------------------------------------------------ motion
    async def home(self, timeout: float = 60.0) -> None:
        await self._move_and_wait("home", True, timeout, "home")

    def _target_ustep(self, position_mm: float) -> int:
        """The microstep target of an absolute move inside the configured travel; a travel end
        between two microsteps goes to the nearest one the controller accepts."""
        lo, hi = self.travel_mm
        if not lo <= position_mm <= hi:
            raise DeviceFault(
                self.name,
                f"target {position_mm:.4f} mm outside the configured travel [{lo}, {hi}] mm",
            )
        u = self.to_ustep(position_mm)
        if "limit_min_ustep" in self.info:
            u = min(max(u, self.info["limit_min_ustep"]), self.info["limit_max_ustep"])
        return u

    async def move_to(
        self,
        position_mm: float,
        speed_mm_s: float | None = None,
        wait: bool = True,
        timeout: float = 60.0,
    ) -> None:
        target = self._target_ustep(position_mm)
        text = f"move abs {target}"
        if speed_mm_s is not None:
            if speed_mm_s <= 0 or speed_mm_s > self.max_speed_mm_s:
                raise DeviceFault(
                    self.name, f"speed {speed_mm_s} mm/s outside (0, {self.max_speed_mm_s}]"
                )
            # firmware 7 per-move form: move abs POS SPEED ACCEL leaves the maxspeed setting alone
            text = zp.move_abs(
                0, 0, target, self.speed_data(speed_mm_s), self.accel_data(self.accel_mm_s2)
            ).text
        await self._move_and_wait(text, wait, timeout, f"move to {position_mm:.3f} mm")

    async def move_relative(
        self, distance_mm: float, wait: bool = True, timeout: float = 60.0
    ) -> None:
        await self._move_and_wait(
            f"move rel {self.to_ustep(distance_mm)}", wait, timeout, f"move by {distance_mm:.3f} mm"
        )

    async def move_at(self, speed_mm_s: float) -> None:
        if abs(speed_mm_s) > self.max_speed_mm_s:
            raise DeviceFault(
                self.name, f"speed {speed_mm_s} mm/s exceeds max_speed_mm_s {self.max_speed_mm_s}"
            )
        self._require()
        await self.axis.ok(f"move vel {self.speed_data(speed_mm_s)}", self.io_timeout_s)

    async def position(self, timeout: float = DEFAULT_TIMEOUT_S) -> tuple[float, int]:
        self._require()
        ustep, stamp = await self.axis.position(timeout)
        return self.to_mm(ustep), stamp

    async def is_moving(self, timeout: float = DEFAULT_TIMEOUT_S) -> bool:
        self._require()
        return await self.axis.busy(timeout)

    async def stop(self, timeout: float = DEFAULT_TIMEOUT_S) -> None:
        await self._stop(timeout)

    async def wait_idle(self, timeout: float = 60.0, poll_s: float = 0.02) -> None:
        self._require()
        await self.axis.wait_idle(timeout, poll_s)


class ZaberRotationStage(_ZaberDevice, RotationStage):
    """A Zaber rotary stage in degrees."""

    def __init__(
        self,
        name: str,
        port: str,
        *,
        baudrate: int = 115200,
        device: int = 1,
        axis: int = 1,
        deg_per_microstep: float = 0.000234375,
        timeout_s: float = 5.0,
        checksum: bool = True,
    ) -> None:
        RotationStage.__init__(self, name)
        self._init_axis(name, port, baudrate, device, axis, timeout_s, checksum)
        self.deg_per_microstep = deg_per_microstep

    @classmethod
    def from_config(cls, name: str, cfg) -> ZaberRotationStage:  # cfg: ZaberRotationConfig
        return cls(
            name,
            cfg.port,
            baudrate=cfg.baudrate,
            device=cfg.device_address,
            axis=cfg.axis,
            deg_per_microstep=cfg.deg_per_microstep,
            timeout_s=cfg.timeout_s,
        )

    async def connect(self, timeout: float = DEFAULT_TIMEOUT_S) -> None:
        await self._open(timeout)

    async def describe(self) -> dict[str, Any]:
        return {
            "model": "Zaber ASCII rotary stage",
            "port": self.port,
            "device_address": self.axis.device,
            "axis": self.axis.axis,
            "deg_per_microstep": self.deg_per_microstep,
            **{k: v for k, v in self.info.items() if k != "warnings"},
        }

    async def move_to(
        self, position: float, speed: float | None = None, wait: bool = True, timeout: float = 60.0
    ) -> None:
        """Absolute rotation (degrees); ``speed`` (deg/s) is sent with the move (firmware 7's
        ``move abs POS SPEED ACCEL``, with the controller's own acceleration)."""
        target = int(round(position / self.deg_per_microstep))
        text = f"move abs {target}"
        if speed is not None:
            if speed <= 0:
                raise DeviceFault(self.name, f"speed {speed} deg/s must be positive")
            self._require()
            accel = await self.axis.get_int("accel", self.io_timeout_s)
            text = zp.move_abs(
                0, 0, target, zp.speed_to_data(speed / self.deg_per_microstep), accel
            ).text
        await self._move_and_wait(text, wait, timeout, f"rotation to {position:.3f} deg")

    async def position(self, timeout: float = DEFAULT_TIMEOUT_S) -> tuple[float, int]:
        self._require()
        ustep, stamp = await self.axis.position(timeout)
        return ustep * self.deg_per_microstep, stamp

    async def is_moving(self, timeout: float = DEFAULT_TIMEOUT_S) -> bool:
        self._require()
        return await self.axis.busy(timeout)

    async def home(self, timeout: float = 60.0) -> None:
        await self._move_and_wait("home", True, timeout, "home")

    async def stop(self, timeout: float = DEFAULT_TIMEOUT_S) -> None:
        await self._stop(timeout)
