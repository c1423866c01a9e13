"""USB HID relay lamps against a fake pyusb device (no hardware)."""

from __future__ import annotations

import time

import pytest
import usb.core

from drivers.errors import DeviceDisconnected, DeviceFault, DeviceTimeout
from drivers.sim.timeloop import run
from drivers.usb_relay import UsbRelayLight, parse_state_report, switch_report


class FakeRelayBoard:
    """Speaks the DCTTECH feature-report protocol on ctrl_transfer, like the V-USB firmware."""

    def __init__(self, serial: str = "QAAMZ", channels: int = 2) -> None:
        self.serial = serial.encode()
        self.channels = channels
        self.state = 0
        self.stuck = False  # contacts that do not follow commands
        self.gone = False  # unplugged
        self.delay_s = 0.0  # a hung USB stack
        self.kernel_driver = True
        self.transfers: list[tuple] = []

    def is_kernel_driver_active(self, interface: int) -> bool:
        return self.kernel_driver

    def detach_kernel_driver(self, interface: int) -> None:
        self.kernel_driver = False

    def attach_kernel_driver(self, interface: int) -> None:
        self.kernel_driver = True

    def ctrl_transfer(
        self, bm_request_type, b_request, w_value, w_index, data_or_length, timeout=None
    ):
        self.transfers.append((bm_request_type, b_request, w_value, w_index, data_or_length))
        if self.delay_s:
            time.sleep(self.delay_s)
        if self.gone:
            raise usb.core.USBError("No such device (it may have been disconnected)", errno=19)
        if self.kernel_driver:
            raise usb.core.USBError("Resource busy", errno=16)
        if (bm_request_type, b_request, w_value) == (0x21, 0x09, 0x0300):
            cmd, ch = data_or_length[0], data_or_length[1]
            if not self.stuck:
                if cmd == 0xFF and 1 <= ch <= self.channels:
                    self.state |= 1 << (ch - 1)
                elif cmd == 0xFD and 1 <= ch <= self.channels:
                    self.state &= ~(1 << (ch - 1))
            return len(data_or_length)
        if (bm_request_type, b_request, w_value) == (0xA1, 0x01, 0x0300):
            return list(self.serial[:5]) + [0, 0, self.state]
        raise usb.core.USBError("Pipe error", errno=32)


def test_reports():
    assert switch_report(2, True) == [0xFF, 2, 0, 0, 0, 0, 0, 0]
    assert switch_report(1, False) == [0xFD, 1, 0, 0, 0, 0, 0, 0]
    assert parse_state_report(b"QAAMZ\x00\x00\x02") == ("QAAMZ", 2)
    with pytest.raises(ValueError, match="outside 1..8"):
        switch_report(9, True)
    with pytest.raises(ValueError, match="has 3 bytes"):
        parse_state_report(b"abc")


def test_switches_and_reads_back():
    board = FakeRelayBoard()

    async def main():
        lamp = UsbRelayLight("halogen_west", channel=2, find_devices=lambda: [board])
        await lamp.connect()
        assert not board.kernel_driver  # usbhid detached while we hold the board
        assert lamp.board_serial == "QAAMZ"
        await lamp.set_on(True)
        assert board.state == 0b10 and await lamp.is_on()
        sets = [t for t in board.transfers if t[0] == 0x21]
        assert sets[-1][:4] == (0x21, 0x09, 0x0300, 0)
        assert list(sets[-1][4]) == [0xFF, 2, 0, 0, 0, 0, 0, 0]
        await lamp.make_safe()
        assert board.state == 0 and not await lamp.is_on()
        assert (await lamp.health()).ok
        assert (await lamp.describe())["channel"] == 2
        await lamp.close()
        assert board.kernel_driver  # handed back

    run(main())


def test_lamp_that_fails_to_switch_is_a_fault():
    board = FakeRelayBoard()
    board.stuck = True

    async def main():
        lamp = UsbRelayLight("halogen_east", channel=1, find_devices=lambda: [board])
        await lamp.connect()
        with pytest.raises(
            DeviceFault, match=r"halogen_east: relay 1 on board QAAMZ was switched on but reads off"
        ):
            await lamp.set_on(True)
        await lamp.close()

    run(main())


def test_board_selection_by_serial():
    a, b = FakeRelayBoard("AAAAA"), FakeRelayBoard("BBBBB")

    async def main():
        lamp = UsbRelayLight("lamp", serial="BBBBB", find_devices=lambda: [a, b])
        await lamp.connect()
        await lamp.set_on(True)
        assert b.state == 1 and a.state == 0
        assert a.kernel_driver  # the board we did not take was handed back at once
        await lamp.close()
        with pytest.raises(DeviceFault, match=r"2 relay boards attached \(\['AAAAA', 'BBBBB'\]\)"):
            await UsbRelayLight(
                "lamp", find_devices=lambda: [FakeRelayBoard("AAAAA"), FakeRelayBoard("BBBBB")]
            ).connect()
        with pytest.raises(DeviceDisconnected, match="no relay board with serial 'CCCCC'"):
            await UsbRelayLight(
                "lamp", serial="CCCCC", find_devices=lambda: [FakeRelayBoard("AAAAA")]
            ).connect()
        with pytest.raises(DeviceDisconnected, match="no USB relay board 16c0:05df found"):
            await UsbRelayLight("lamp", find_devices=lambda: []).connect()

    run(main())


def test_unplugged_and_hung_boards():
    board = FakeRelayBoard()

    async def main():
        lamp = UsbRelayLight("lamp", find_devices=lambda: [board], timeout_s=0.5)
        await lamp.connect()
        board.delay_s = 0.2
        with pytest.raises(
            DeviceTimeout, match=r"lamp: switching relay 1 on took longer than 0.05 s"
        ):
            await lamp.set_on(True, timeout=0.05)
        board.delay_s = 0.0
        board.gone = True
        with pytest.raises(DeviceDisconnected, match="relay board gone"):
            await lamp.is_on()
        with pytest.raises(DeviceDisconnected, match="not connected"):
            await lamp.set_on(False)
        assert not (await lamp.health()).ok
        await lamp.close()

    run(main())


def test_from_config():
    from plantfuse_station.config import UsbRelayConfig

    cfg = UsbRelayConfig(
        kind="usb_relay",
        name="lamp",
        position_mm=(0, 0, 500),
        channel=3,
        serial="QAAMZ",
        warmup_s=4.0,
    )
    lamp = UsbRelayLight.from_config("lamp", cfg)
    assert (lamp.channel, lamp.serial, lamp.warmup_s, lamp.vendor_id) == (3, "QAAMZ", 4.0, 0x16C0)
