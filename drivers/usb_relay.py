"""Lamps on a USB HID relay board: the common DCTTECH "USBRelayN" boards (V-USB, 16c0:05df).

The board is a HID device with one 8-byte feature report (report id 0):

* SET_REPORT ``[0xFF, ch, 0, 0, 0, 0, 0, 0]`` closes relay ``ch`` (1-8), ``[0xFD, ch, ...]``
  opens it (``0xFE``/``0xFC``: all on/off);
* GET_REPORT returns ``[s0..s4, 0, 0, state]``: a 5-character board serial (several boards
  share the VID:PID, so the serial tells them apart) and the relay states, bit ``ch-1``.

Control transfers go through pyusb (imported on :meth:`UsbRelayLight.connect`, not before).
Blocking USB calls run on a one-thread executor per board, each with a timeout. Every switch
is read back: a board whose state byte does not follow (it lost power, ignored the report) is a
:class:`drivers.errors.DeviceFault`, not a silently dark scan. The state byte is the coil the board
drives, not the contact or the lamp: a welded contact reads as commanded; the capture senses it
with the camera (``dark_level_dn``, docs/hardware.md, "Lamps").
"""

from __future__ import annotations

import errno
from typing import Any, Callable, Iterable

from drivers.base import DEFAULT_TIMEOUT_S, DeviceHealth, Light
from drivers.blocking import BlockingWorker
from drivers.errors import DeviceDisconnected, DeviceFault, DeviceTimeout

VENDOR_ID = 0x16C0
PRODUCT_ID = 0x05DF
CMD_ON, CMD_OFF, CMD_ALL_ON, CMD_ALL_OFF = 0xFF, 0xFD, 0xFE, 0xFC
REPORT_LEN = 8
# HID class requests on interface 0, feature report id 0 (HID 1.11, section 7.2)
_SET_REPORT = (0x21, 0x09, 0x0300, 0)
GET_REPORT = (0xA1, 0x01, 0x0300, 0)


def switch_report(channel: int, on: bool) -> list[int]:
    """The feature report that switches ``channel`` (1-8)."""
    if not 1 <= channel <= 8:
        raise ValueError(f"relay channel {channel} outside 1..8")
    return [CMD_ON if on else CMD_OFF, channel] + [0] * (REPORT_LEN - 2)


def parse_state_report(report: Iterable[int]) -> tuple[str, int]:
    """(board serial, relay state bits) of a GET_REPORT answer."""
    data = bytes(report)
    if len(data) < REPORT_LEN:
        raise ValueError(f"feature report has {len(data)} bytes, expected {REPORT_LEN}: {data!r}")
    serial = data[:5].rstrip(b"\x00").decode("ascii", errors="replace")
    return serial, data[7]


class UsbRelayLight(Light):
    """One lamp on one channel of a USB HID relay board.

    ``find_devices`` returns the candidate pyusb devices (default: ``usb.core.find`` by
    VID:PID); tests pass fakes with the same ``ctrl_transfer`` method.
    """

    def __init__(
        self,
        name: str,
        channel: int = 1,
        *,
        serial: str | None = None,
        vendor_id: int = VENDOR_ID,
        product_id: int = PRODUCT_ID,
        timeout_s: float = 2.0,
        warmup_s: float = 0.0,
        find_devices: Callable[[], list[Any]] | None = None,
    ) -> None:
        super().__init__(name)
        if not 1 <= channel <= 8:
            raise ValueError(f"{name}: relay channel {channel} outside 1..8")
        self.channel = channel
        self.serial = serial
        self.vendor_id = vendor_id
        self.product_id = product_id
        self.timeout_s = timeout_s
        self.warmup_s = warmup_s
        self._find = find_devices
        self._dev: Any = None
        self._detached = False
        self._worker = BlockingWorker(name)
        self.board_serial: str | None = None

    @classmethod
    def from_config(cls, name: str, cfg) -> UsbRelayLight:  # cfg: UsbRelayConfig
        return cls(
            name,
            cfg.channel,
            serial=cfg.serial,
            vendor_id=cfg.vendor_id,
            product_id=cfg.product_id,
            timeout_s=cfg.timeout_s,
            warmup_s=cfg.warmup_s,
        )

    # ------------------------------------------------------------------ blocking calls, off the loop
    async def _call(self, fn: Callable[[], Any], timeout: float, what: str) -> Any:
        return await self._worker.call(fn, timeout, what, self._map_error)

    def _map_error(self, e: Exception, what: str) -> Exception:
        if type(e).__name__ == "USBTimeoutError" or getattr(e, "errno", None) == errno.ETIMEDOUT:
            return DeviceTimeout(self.name, f"{what}: USB timeout")
        if getattr(e, "errno", None) in (
            errno.ENODEV,
            errno.ENXIO,
            errno.EPIPE,
        ) or "No such device" in str(e):
            self._dev = None
            return DeviceDisconnected(self.name, f"{what}: relay board gone ({e})")
        return DeviceFault(self.name, f"{what}: USB error {e}")

    def _usb_timeout_ms(self) -> int:
        return max(1, int(self.timeout_s * 1000))

    def _read_report(self, dev: Any) -> tuple[str, int]:
        report = dev.ctrl_transfer(*GET_REPORT, REPORT_LEN, self._usb_timeout_ms())
        try:
            return parse_state_report(report)
        except ValueError as e:
            raise DeviceFault(self.name, str(e)) from None

    # ------------------------------------------------------------------ lifecycle
    def _default_find(self) -> list[Any]:
        try:
            import usb.core  # pyusb, a core dependency, imported only when a board is used
        except ImportError:
            raise DeviceFault(
                self.name, "pyusb (a core dependency) is not installed: pip install pyusb"
            ) from None
        try:
            return list(
                usb.core.find(find_all=True, idVendor=self.vendor_id, idProduct=self.product_id)
                or []
            )
        except usb.core.NoBackendError:
            raise DeviceFault(
                self.name, "pyusb found no libusb backend; install libusb-1.0"
            ) from None

    def _open(self) -> tuple[Any, str, bool]:
        devices = (self._find or self._default_find)()
        if not devices:
            raise DeviceDisconnected(
                self.name, f"no USB relay board {self.vendor_id:04x}:{self.product_id:04x} found"
            )
        found: dict[str, Any] = {}
        for dev in devices:
            detached = False
            if hasattr(dev, "is_kernel_driver_active") and dev.is_kernel_driver_active(0):
                dev.detach_kernel_driver(0)  # usbhid holds the interface; class requests need it
                detached = True
            serial, _ = self._read_report(dev)
            if self.serial is None or serial == self.serial:
                found[serial] = (dev, detached)
            elif detached:
                dev.attach_kernel_driver(0)
        if self.serial is not None and self.serial not in found:
            raise DeviceDisconnected(
                self.name,
                f"no relay board with serial {self.serial!r} "
                f"(found {sorted(self._serials_of(devices))})",
            )
        if len(found) > 1:
            raise DeviceFault(
                self.name,
                f"{len(found)} relay boards attached ({sorted(found)}); "
                f"set 'serial' in the light's config",
            )
        serial, (dev, detached) = next(iter(found.items()))
        return dev, serial, detached

    def _serials_of(self, devices: list[Any]) -> list[str]:
        out = []
        for dev in devices:
            try:
                out.append(self._read_report(dev)[0])
            except Exception:  # noqa: BLE001 - listing for an error message only
                pass
        return out

    async def connect(self, timeout: float = DEFAULT_TIMEOUT_S) -> None:
        if self._dev is not None:
            return
        self._dev, self.board_serial, self._detached = await self._call(
            self._open, timeout, "opening the relay board"
        )

    async def close(self) -> None:
        dev, self._dev = self._dev, None
        if dev is not None and self._detached:
            try:
                await self._call(
                    lambda: dev.attach_kernel_driver(0), self.timeout_s, "re-attaching usbhid"
                )
            except Exception:  # noqa: BLE001 - closing never raises
                pass
        self._worker.shutdown()

    async def describe(self) -> dict[str, Any]:
        return {
            "model": "USB HID relay board (DCTTECH USBRelay)",
            "usb_id": f"{self.vendor_id:04x}:{self.product_id:04x}",
            "board_serial": self.board_serial,
            "channel": self.channel,
            "warmup_s": self.warmup_s,
        }

    # ------------------------------------------------------------------ switching
    def _require(self) -> Any:
        if self._dev is None:
            raise DeviceDisconnected(self.name, "not connected")
        return self._dev

    async def set_on(self, on: bool, timeout: float = DEFAULT_TIMEOUT_S) -> None:
        dev = self._require()
        report = switch_report(self.channel, on)

        def switch() -> int:
            dev.ctrl_transfer(*_SET_REPORT, report, self._usb_timeout_ms())
            return self._read_report(dev)[1]

        state = await self._call(
            switch, timeout, f"switching relay {self.channel} {'on' if on else 'off'}"
        )
        actual = bool(state >> (self.channel - 1) & 1)
        if actual != on:
            raise DeviceFault(
                self.name,
                f"relay {self.channel} on board {self.board_serial} was switched "
                f"{'on' if on else 'off'} but reads {'on' if actual else 'off'}",
            )

    async def is_on(self, timeout: float = DEFAULT_TIMEOUT_S) -> bool:
        dev = self._require()
        _, state = await self._call(
            lambda: self._read_report(dev), timeout, "reading the relay state"
        )
        return bool(state >> (self.channel - 1) & 1)

    async def health(self) -> DeviceHealth:
        try:
            on = await self.is_on(self.timeout_s)
        except Exception as e:  # noqa: BLE001 - health reports, never raises
            return DeviceHealth(False, str(e))
        return DeviceHealth(
            True, "on" if on else "off", {"on": on, "board_serial": self.board_serial}
        )
