"""What is plugged in: the devices and SDKs a station could use, for ``plantfuse devices list``.

Each ``find_*`` function returns :class:`Found` rows and never raises: a missing SDK or a
permission problem is a row saying so (the bring-up question is exactly "what does this
machine see, and why not").
"""

from __future__ import annotations

import glob
import importlib.util
import os
from dataclasses import asdict, dataclass, field
from typing import Any

RELAY_IDS = [(0x16C0, 0x05DF)]  # DCTTECH USBRelayN boards (drivers/usb_relay.py)


@dataclass
class Found:
    family: str  # serial, usb_relay, pylon, realsense, gentl, sdk
    name: str
    detail: str = ""
    ids: dict[str, Any] = field(default_factory=dict)
    problem: str = ""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def find_serial_ports() -> list[Found]:
    """Serial ports with their USB vendor/product id and serial number (pyserial)."""
    try:
        from serial.tools import list_ports
    except ImportError:
        return [Found("serial", "-", problem="pyserial not installed")]
    out = []
    for p in sorted(list_ports.comports(), key=lambda p: p.device):
        ids = {}
        if p.vid is not None:
            ids = {
                "vid": f"{p.vid:04x}",
                "pid": f"{p.pid:04x}",
                "serial_number": p.serial_number or "",
            }
        out.append(Found("serial", p.device, p.description if p.description != "n/a" else "", ids))
    return out


def find_usb_relays() -> list[Found]:
    """USB HID relay boards by VID:PID, with their board serial when the device can be read."""
    try:
        import usb.core

        from .usb_relay import REPORT_LEN, GET_REPORT, parse_state_report
    except ImportError:
        return [Found("usb_relay", "-", problem="pyusb not installed")]
    out = []
    for vid, pid in RELAY_IDS:
        try:
            devices = list(usb.core.find(find_all=True, idVendor=vid, idProduct=pid) or [])
        except Exception as e:  # noqa: BLE001 - no libusb backend
            return [Found("usb_relay", "-", problem=f"cannot scan USB: {e}")]
        for d in devices:
            ids = {"vid": f"{vid:04x}", "pid": f"{pid:04x}", "bus": d.bus, "address": d.address}
            try:
                serial, state = parse_state_report(d.ctrl_transfer(*GET_REPORT, REPORT_LEN, 500))
                out.append(
                    Found(
                        "usb_relay",
                        f"relay board {serial}",
                        f"relay state bits {state:08b}",
                        {**ids, "serial": serial},
                    )
                )
            except Exception as e:  # noqa: BLE001 - permissions: see deploy/99-plantfuse.rules
                out.append(
                    Found(
                        "usb_relay",
                        f"bus {d.bus} address {d.address}",
                        ids=ids,
                        problem=f"cannot read the board ({e}); see deploy/99-plantfuse.rules",
                    )
                )
    return out


def find_pylon_cameras() -> list[Found]:
    """Cameras the pylon SDK enumerates (GigE, USB3; emulated ones when PYLON_CAMEMU is set)."""
    try:
        from pypylon import pylon
    except ImportError:
        return [
            Found(
                "pylon",
                "-",
                problem="pypylon not installed: pip install 'plantfuse-station[pylon]'",
            )
        ]
    out = []
    try:
        for d in pylon.TlFactory.GetInstance().EnumerateDevices():
            out.append(
                Found(
                    "pylon",
                    f"{d.GetVendorName()} {d.GetModelName()}",
                    d.GetDeviceClass(),
                    {"serial_number": d.GetSerialNumber(), "user_id": d.GetUserDefinedName()},
                )
            )
    except Exception as e:  # noqa: BLE001
        out.append(Found("pylon", "-", problem=f"enumeration failed: {e}"))
    return out


def find_realsense() -> list[Found]:
    """RealSense devices librealsense sees."""
    try:
        import pyrealsense2 as rs
    except ImportError:
        return [
            Found(
                "realsense",
                "-",
                problem="pyrealsense2 not installed: pip install 'plantfuse-station[realsense]'",
            )
        ]
    out = []
    try:
        for d in rs.context().query_devices():

            def info(key: str, d=d) -> str:
                f = getattr(rs.camera_info, key)
                return d.get_info(f) if d.supports(f) else ""

            out.append(
                Found(
                    "realsense",
                    info("name"),
                    f"firmware {info('firmware_version')}, USB {info('usb_type_descriptor')}",
                    {"serial_number": info("serial_number")},
                )
            )
    except Exception as e:  # noqa: BLE001
        out.append(Found("realsense", "-", problem=f"query failed: {e}"))
    return out


def find_gentl_producers() -> list[Found]:
    """GenTL producers (``.cti``) on GENICAM_GENTL64_PATH, for the ``genicam`` (harvesters) driver."""
    path = os.environ.get("GENICAM_GENTL64_PATH", "")
    if not path:
        return [Found("gentl", "-", problem="GENICAM_GENTL64_PATH is not set")]
    out = []
    for folder in filter(None, path.split(os.pathsep)):
        ctis = sorted(glob.glob(os.path.join(folder, "*.cti")))
        if not os.path.isdir(folder):
            out.append(Found("gentl", folder, problem="folder does not exist"))
        for cti in ctis:
            out.append(Found("gentl", os.path.basename(cti), folder))
    return out or [Found("gentl", "-", problem=f"no .cti file on GENICAM_GENTL64_PATH ({path})")]


SDK_MODULES = [
    ("pyk4a", "Azure Kinect SDK (pyk4a)", "kinect-azure"),
    ("pylibfreenect2", "Kinect V2 (libfreenect2)", "kinect-v2"),
    ("harvesters", "GenICam (harvesters)", "genicam"),
    ("ximea", "XIMEA API", "ximea"),
    ("pypylon", "Basler pylon (pypylon)", "pylon"),
    ("pyrealsense2", "Intel RealSense (pyrealsense2)", "realsense"),
]


def find_sdks() -> list[Found]:
    """Which vendor SDK Python modules are importable (found, not imported: some load drivers)."""
    out = []
    for module, label, extra in SDK_MODULES:
        present = importlib.util.find_spec(module) is not None
        out.append(
            Found(
                "sdk",
                label,
                "installed" if present else f"absent (extra [{extra}])",
                {"module": module},
            )
        )
    return out


def find_all() -> list[Found]:
    out: list[Found] = []
    for family, fn in (
        ("serial", find_serial_ports),
        ("usb_relay", find_usb_relays),
        ("pylon", find_pylon_cameras),
        ("realsense", find_realsense),
        ("gentl", find_gentl_producers),
        ("sdk", find_sdks),
    ):
        rows = fn()
        out += rows or [Found(family, "-", problem="none found")]
    return out
