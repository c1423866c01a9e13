"""Basler pylon cameras (pypylon, extra ``pylon``): a pushbroom line camera and a snapshot
mosaic camera, both GenICam area sensors under the hood.

:class:`PylonGrabber` owns the SDK camera: it opens it by serial number or DeviceUserID,
writes ROI, pixel format, exposure, frame rate and trigger into the node map, and grabs on its
own thread into a bounded buffer (a full buffer drops the newest frame and counts it, as a
camera's own buffer overrun does). Frames the SDK delivers incomplete are counted from the
SDK's stream statistics (``Statistic_Failed_Buffer_Count``, ``Statistic_Buffer_Underrun_Count``)
and show as gaps in the block ids. Device timestamps (``TimeStamp`` ticks) are mapped to host
time by :class:`drivers.vendor.DeviceClockMap`; a device that gives none (pylon's camera
emulation reports 0) is stamped at host arrival minus the exposure, and ``describe`` says so.

Every SDK call that can block runs off the event loop (the grab thread, or the device's
:class:`~drivers.blocking.BlockingWorker`). The suite runs these drivers against pylon's own
camera emulation (``PYLON_CAMEMU=N``), which has the real node map and stream grabber.
"""

from __future__ import annotations

import asyncio
import collections
import json
import math
import os
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, AsyncIterator

import numpy as np
from numpy.typing import NDArray

from .base import (
    DEFAULT_TIMEOUT_S,
    DeviceHealth,
    LineFrame,
    LineScanCamera,
    SnapshotCamera,
    SnapshotFrame,
)
from .blocking import BlockingWorker, require_module
from .clock import now_ns
from .errors import DeviceDisconnected, DeviceError, DeviceFault, DeviceTimeout
from .vendor import DeviceClockMap, demosaic_snapshot
from .aio import wait_for

EMULATOR_CLASS = "BaslerCamEmu"
GRAB_POLL_MS = 100  # the grab thread's RetrieveResult timeout: how fast it notices a stop


def _pylon(device: str):
    return require_module(device, "pypylon.pylon", "pylon"), require_module(
        device, "pypylon.genicam", "pylon"
    )


def load_wavelengths(path: str | Path, bands: int) -> NDArray[np.float64]:
    """Band centre wavelengths (nm) from a camera calibration file: a JSON list (or an object
    with ``wavelengths_nm``) or a text column, one value per band, strictly increasing."""
    path = Path(path)
    text = path.read_text()
    try:
        data = json.loads(text)
        values = data["wavelengths_nm"] if isinstance(data, dict) else data
    except json.JSONDecodeError:
        values = [
            line.split(",")[0]
            for line in text.splitlines()
            if line.strip() and not line.startswith("#")
        ]
    except (KeyError, TypeError):
        raise ValueError(
            f"{path}: a JSON wavelength file is a list or has 'wavelengths_nm'"
        ) from None
    try:
        wl = np.asarray([float(v) for v in values], np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: not a list of wavelengths in nm ({e})") from None
    if wl.size != bands:
        raise ValueError(f"{path}: {wl.size} wavelengths for a camera of {bands} bands")
    if wl.size > 1 and not np.all(np.diff(wl) > 0):
        i = int(np.argmin(np.diff(wl)))
        raise ValueError(
            f"{path}: wavelengths must increase; band {i + 2} ({wl[i + 1]} nm) follows band {i + 1} ({wl[i]} nm)"
        )
    return wl


@dataclass
class GrabbedFrame:
    block_id: int
    device_ticks: int
    host_mono_s: float  # time.monotonic() at arrival (the default event loop's clock)
    image: NDArray
    trigger_mono_s: float | None = None  # when the host fired its software trigger


def _read_user_id(pylon: Any, tlf: Any, d: Any) -> str | None:
    """A camera's DeviceUserID read from its node map (opened and closed again); None when it
    cannot be opened (in use by another process) or has no such node."""
    probe = pylon.InstantCamera(tlf.CreateDevice(d))
    try:
        probe.Open()
        return probe.DeviceUserID.Value
    except Exception:  # noqa: BLE001 - in use by another process, or no such node
        return None
    finally:
        if probe.IsOpen():
            probe.Close()
        probe.DestroyDevice()


class PylonGrabber:
    """One pylon camera: open, configure, grab on a thread into a bounded buffer, statistics."""

    def __init__(
        self,
        name: str,
        cfg,
        width: int,
        height: int,
        frame_rate_hz: float | None,
        exposure_ms: float,
        capacity: int,
    ) -> None:
        self.name = name
        self.cfg = cfg
        self.width, self.height = width, height
        self.frame_rate_hz = frame_rate_hz
        self.exposure_ms = exposure_ms
        self.capacity = capacity
        self.worker = BlockingWorker(name)
        self.cam: Any = None
        self.identity: dict[str, Any] = {}
        self._pylon: Any = None
        self._genicam: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._buf: collections.deque[GrabbedFrame] = collections.deque()
        self._lock = threading.Lock()
        self._error: DeviceError | None = None
        self._waiter: tuple[asyncio.AbstractEventLoop, asyncio.Event] | None = None
        self.overruns = 0  # frames dropped because the host buffer was full
        self.late_triggers = 0  # of which the host overslept its slot
        self.missed_triggers = (
            0  # software trigger slots the camera was not ready for (or the host late)
        )
        self._trigger_thread: threading.Thread | None = None
        self._triggers: collections.deque[float] = collections.deque()
        self.incomplete = 0  # frames the SDK delivered incomplete (failed buffers)
        self.sdk_failed = 0
        self.sdk_underruns = 0
        self._stat0 = (0, 0)
        self.tick_hz = 1e9
        self.timestamp_source = "device"
        self.clock = DeviceClockMap()

    # ------------------------------------------------------------------ open / configure
    def _find(self, pylon) -> Any:
        """The device to open: by serial number, or by DeviceUserID (as enumerated, else read
        from each candidate's node map: some transports do not enumerate it), else the first.
        Emulated cameras (device class BaslerCamEmu) only when the config asks for emulation."""
        if self.cfg.emulation:
            self._enable_emulation()
        tlf = pylon.TlFactory.GetInstance()
        found = list(tlf.EnumerateDevices())
        devices = [
            d for d in found if (d.GetDeviceClass() == EMULATOR_CLASS) == bool(self.cfg.emulation)
        ]
        want_sn, want_uid = self.cfg.serial_number, self.cfg.user_id
        for d in devices:
            if want_sn and d.GetSerialNumber() != want_sn:
                continue
            if want_uid and d.GetUserDefinedName() != want_uid:
                continue
            return tlf.CreateDevice(d)
        if want_uid:
            for d in devices:
                if _read_user_id(pylon, tlf, d) == want_uid:
                    return tlf.CreateDevice(d)
        seen = ", ".join(
            f"{d.GetModelName()} sn {d.GetSerialNumber()}"
            + (f" id {d.GetUserDefinedName()!r}" if d.GetUserDefinedName() else "")
            for d in found
        )
        what = (
            f"serial number {want_sn}"
            if want_sn
            else f"user id {want_uid!r}"
            if want_uid
            else "any camera"
        )
        kind = "emulated " if self.cfg.emulation else ""
        raise DeviceDisconnected(
            self.name, f"no {kind}pylon camera with {what} (found: {seen or 'none'})"
        )

    def _enable_emulation(self) -> None:
        """Ask pylon for enough emulated cameras (numbered 0815-0000, 0815-0001, ...) to include the
        configured serial number."""
        m = re.fullmatch(r"0815-(\d{4})", self.cfg.serial_number or "")
        need = int(m.group(1)) + 1 if m else 1
        if int(os.environ.get("PYLON_CAMEMU", "0") or 0) < need:
            os.environ["PYLON_CAMEMU"] = str(need)

    def open_blocking(self) -> None:
        pylon = self._pylon
        cam = pylon.InstantCamera(self._find(pylon))
        cam.Open()
        try:
            self._configure_blocking(cam)
        except BaseException:
            cam.Close()
            raise
        info = cam.GetDeviceInfo()
        self.identity = {
            "vendor": info.GetVendorName(),
            "model": info.GetModelName(),
            "serial_number": info.GetSerialNumber(),
            "user_id": info.GetUserDefinedName(),
            "device_class": info.GetDeviceClass(),
            "firmware": self._read(cam, "DeviceFirmwareVersion"),
        }
        tick = self._read(cam, "GevTimestampTickFrequency")
        self.tick_hz = float(self.cfg.timestamp_tick_hz or tick or 1e9)
        self.cam = cam

    def _node(self, cam, *names):
        """The first of ``names`` the node map has and can write (SFNC names differ between
        camera generations: ExposureTime / ExposureTimeAbs, AcquisitionFrameRate / ...Abs)."""
        genicam = self._genicam
        nm = cam.GetNodeMap()
        for n in names:
            node = nm.GetNode(n)
            if node is not None and genicam.IsWritable(node):
                return node
        raise DeviceFault(self.name, f"the camera has no writable {' or '.join(names)}")

    def _read(self, cam, name: str) -> Any:
        node = cam.GetNodeMap().GetNode(name)
        if node is None or not self._genicam.IsReadable(node):
            return None
        return node.GetValue()

    def _configure_blocking(self, cam) -> None:
        cfg = self.cfg
        cam.MaxNumBuffer.Value = int(cfg.device_buffers)
        cam.OffsetX.Value = 0
        cam.OffsetY.Value = 0
        sw = self._read(cam, "SensorWidth") or int(cam.WidthMax.Value)
        sh = self._read(cam, "SensorHeight") or int(cam.HeightMax.Value)
        if cfg.offset_x + self.width > sw or cfg.offset_y + self.height > sh:
            raise DeviceFault(
                self.name,
                f"ROI {self.width} x {self.height} at ({cfg.offset_x}, {cfg.offset_y}) does "
                f"not fit the {sw} x {sh} sensor",
            )
        cam.OffsetX.Value = 0
        cam.OffsetY.Value = 0
        cam.Width.Value = self.width
        cam.Height.Value = self.height
        cam.OffsetX.Value = cfg.offset_x
        cam.OffsetY.Value = cfg.offset_y
        if cam.PixelFormat.Value != cfg.pixel_format:
            if cfg.pixel_format not in cam.PixelFormat.Symbolics:
                raise DeviceFault(
                    self.name,
                    f"pixel format {cfg.pixel_format} not offered "
                    f"(camera has {', '.join(cam.PixelFormat.Symbolics)})",
                )
            cam.PixelFormat.Value = cfg.pixel_format
        if cfg.test_image is not None and self._read(cam, "TestImageSelector") is not None:
            cam.TestImageSelector.Value = cfg.test_image
        self._set_exposure(cam, self.exposure_ms)
        if cfg.trigger == "free_run" and self.frame_rate_hz is not None:
            self._set_rate(cam, self.frame_rate_hz)
        cam.TriggerSelector.Value = "FrameStart"
        if cfg.trigger == "free_run":
            cam.TriggerMode.Value = "Off"
        else:  # the trigger sets the rate; the camera's own rate limit must not hold it back
            enable = cam.GetNodeMap().GetNode("AcquisitionFrameRateEnable")
            if enable is not None and self._genicam.IsWritable(enable):
                enable.SetValue(False)
            cam.TriggerMode.Value = "On"
            cam.TriggerSource.Value = cfg.trigger_line if cfg.trigger == "line" else "Software"
            if cfg.trigger == "line":
                cam.TriggerActivation.Value = cfg.trigger_activation

    def _set_exposure(self, cam, exposure_ms: float) -> None:
        if self._read(cam, "ExposureAuto") is not None:
            cam.ExposureAuto.Value = "Off"
        self._node(cam, "ExposureTime", "ExposureTimeAbs").SetValue(
            float(exposure_ms * 1000.0)
        )  # microseconds

    def _set_rate(self, cam, rate_hz: float) -> None:
        enable = cam.GetNodeMap().GetNode("AcquisitionFrameRateEnable")
        if enable is not None and self._genicam.IsWritable(enable):
            enable.SetValue(True)
        self._node(cam, "AcquisitionFrameRate", "AcquisitionFrameRateAbs").SetValue(float(rate_hz))
        got = self._read(cam, "ResultingFrameRate") or self._read(cam, "ResultingFrameRateAbs")
        if got is not None and got < rate_hz * 0.995:
            raise DeviceFault(
                self.name,
                f"the camera reaches {got:.2f} fps with this exposure and ROI, "
                f"not the {rate_hz} fps configured",
            )

    async def open(self, timeout: float) -> None:
        self._pylon, self._genicam = _pylon(self.name)
        if self.cam is not None:
            await self.close_camera()
        self._error = None
        await self.worker.call(
            self.open_blocking, timeout, "opening the pylon camera", self._map_error
        )

    async def reconfigure(self, frame_rate_hz: float | None, exposure_ms: float) -> None:
        cam = self.require()

        def set_() -> None:
            self._set_exposure(cam, exposure_ms)
            if frame_rate_hz is not None and self.cfg.trigger == "free_run":
                self._set_rate(cam, frame_rate_hz)

        await self.worker.call(
            set_, DEFAULT_TIMEOUT_S, "configuring the pylon camera", self._map_error
        )
        self.frame_rate_hz, self.exposure_ms = frame_rate_hz, exposure_ms

    def require(self) -> Any:
        if self.cam is None:
            raise DeviceDisconnected(self.name, "not connected")
        return self.cam

    def _map_error(self, e: Exception, what: str) -> Exception:
        genicam = self._genicam
        if genicam is not None and isinstance(e, genicam.TimeoutException):
            return DeviceTimeout(self.name, f"{what}: {str(e).split('.')[0]}")
        if self.cam is not None and self._removed():
            return DeviceDisconnected(
                self.name, f"{what}: the camera was removed ({type(e).__name__})"
            )
        return DeviceFault(
            self.name, f"{what}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
        )

    def _removed(self) -> bool:
        try:
            return bool(self.cam.IsCameraDeviceRemoved())
        except Exception:  # noqa: BLE001
            return True

    # ------------------------------------------------------------------ grabbing
    def _statistics(self) -> tuple[int, int]:
        cam = self.cam
        try:
            sg = cam.GetStreamGrabberNodeMap()
            failed = sg.GetNode("Statistic_Failed_Buffer_Count")
            under = sg.GetNode("Statistic_Buffer_Underrun_Count")
            return (
                int(failed.GetValue()) if failed is not None else 0,
                int(under.GetValue()) if under is not None else 0,
            )
        except Exception:  # noqa: BLE001 - statistics are best effort on a vanished device
            return self.sdk_failed + self._stat0[0], self.sdk_underruns + self._stat0[1]

    def _update_statistics(self) -> None:
        failed, under = self._statistics()
        self.sdk_failed = max(0, failed - self._stat0[0])
        self.sdk_underruns = max(0, under - self._stat0[1])

    async def start(self) -> None:
        cam = self.require()
        if self._thread is not None:
            return
        self._stop.clear()
        self._error = None
        with self._lock:
            self._buf.clear()
        loop = asyncio.get_running_loop()
        self._waiter = (loop, asyncio.Event())

        def start_() -> None:
            cam.StartGrabbing(self._pylon.GrabStrategy_OneByOne)
            self._stat0 = self._statistics()

        await self.worker.call(start_, DEFAULT_TIMEOUT_S, "starting acquisition", self._map_error)
        self._thread = threading.Thread(
            target=self._grab_loop, name=f"grab-{self.name}", daemon=True
        )
        self._thread.start()
        if self.cfg.trigger == "software" and self.frame_rate_hz:
            self._triggers.clear()
            self._trigger_thread = threading.Thread(
                target=self._trigger_loop, name=f"trigger-{self.name}", daemon=True
            )
            self._trigger_thread.start()

    def _trigger_loop(self) -> None:
        """Host-timed software triggers at ``frame_rate_hz`` on an absolute schedule (a late
        wake-up does not shift the later triggers); a slot the camera is not ready for, or that
        the host overslept by a whole period, is a missed line and counted."""
        pylon, cam = self._pylon, self.cam
        period = 1.0 / float(self.frame_rate_hz)  # type: ignore[arg-type]
        t0, k = time.monotonic(), 0
        while not self._stop.is_set():
            delay = t0 + k * period - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                break
            late = int(-delay // period) if delay < 0 else 0
            if late:
                self.missed_triggers += late
                self.late_triggers += late
                k += late
            k += 1
            try:
                # ready before the next slot: a trigger fired late in its slot is a line stamped late
                # (positions come from the stamp), a slot with no trigger is a line lost
                wait_ms = max(1, int((t0 + k * period - time.monotonic()) * 1000))
                if not cam.WaitForFrameTriggerReady(wait_ms, pylon.TimeoutHandling_Return):
                    self.missed_triggers += 1
                    continue
                t = time.monotonic()
                with self._lock:
                    self._triggers.append(t)
                cam.ExecuteSoftwareTrigger()
            except Exception:  # noqa: BLE001 - stopped or removed: the grab loop reports it
                break

    def _notify(self) -> None:
        w = self._waiter
        if w is not None:
            try:
                w[0].call_soon_threadsafe(w[1].set)
            except RuntimeError:  # loop closed
                pass

    def _grab_loop(self) -> None:
        pylon, genicam, cam = self._pylon, self._genicam, self.cam
        while not self._stop.is_set():
            try:
                res = cam.RetrieveResult(GRAB_POLL_MS, pylon.TimeoutHandling_Return)
            except Exception as e:  # noqa: BLE001
                if self._stop.is_set() or not cam.IsGrabbing():
                    break
                self._error = self._map_error(e, "grabbing")  # type: ignore[assignment]
                break
            if res is None or not res.IsValid():
                if cam.IsCameraDeviceRemoved():
                    self._error = DeviceDisconnected(
                        self.name, "the camera was removed while grabbing"
                    )
                    break
                if not cam.IsGrabbing():
                    break
                continue
            with self._lock:
                trig = self._triggers.popleft() if self._triggers else None
            try:
                if not res.GrabSucceeded():
                    self.incomplete += 1
                    continue
                frame = GrabbedFrame(
                    int(res.BlockID), int(res.TimeStamp), time.monotonic(), res.GetArray(), trig
                )
            except genicam.GenericException as e:
                self._error = self._map_error(e, "reading a frame")  # type: ignore[assignment]
                break
            finally:
                res.Release()
            with self._lock:
                if len(self._buf) >= self.capacity:
                    self.overruns += 1
                else:
                    self._buf.append(frame)
            self._notify()
        self._notify()

    async def next_frame(self, timeout: float) -> GrabbedFrame:
        """The oldest buffered frame; :class:`DeviceTimeout` if none arrives in ``timeout``."""
        if self._waiter is None:
            raise DeviceFault(self.name, "acquisition not started")
        event = self._waiter[1]
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while True:
            with self._lock:
                if self._buf:
                    return self._buf.popleft()
                event.clear()
            if self._error is not None:
                raise self._error
            if self._thread is None or not self._thread.is_alive():
                raise DeviceDisconnected(self.name, "acquisition stopped")
            left = deadline - loop.time()
            if left <= 0:
                raise DeviceTimeout(
                    self.name,
                    f"no frame within {timeout:.2f} s "
                    f"(trigger {self.cfg.trigger}{'' if self.cfg.trigger != 'line' else ' on ' + self.cfg.trigger_line})",
                )
            try:
                await wait_for(event.wait(), left)
            except asyncio.TimeoutError:
                pass

    def host_stamp_ns(self, frame: GrabbedFrame) -> int:
        """Host UTC ns of the frame's exposure start: from the device clock when it ticks,
        else arrival minus the exposure (declared in ``timestamp_source``)."""
        loop = asyncio.get_running_loop()
        arrival = now_ns() - int((loop.time() - frame.host_mono_s) * 1e9)
        if frame.trigger_mono_s is not None and frame.device_ticks <= 0:
            self.timestamp_source = "host_software_trigger"
            return arrival - int((frame.host_mono_s - frame.trigger_mono_s) * 1e9)
        if frame.device_ticks > 0:
            self.timestamp_source = "device"
            dev_ns = int(frame.device_ticks * (1e9 / self.tick_hz))
            return self.clock.to_host(dev_ns, arrival - int(self.exposure_ms * 1e6))
        self.timestamp_source = "host_arrival_minus_exposure"
        return arrival - int(self.exposure_ms * 1e6)

    async def stop(self) -> None:
        thread, self._thread = self._thread, None
        trigger, self._trigger_thread = self._trigger_thread, None
        self._stop.set()
        if trigger is not None:
            await asyncio.get_running_loop().run_in_executor(None, trigger.join, 5.0)
        cam = self.cam
        if cam is not None:

            def stop_() -> None:
                cam.StopGrabbing()
                if thread is not None:
                    thread.join(5.0)
                self._update_statistics()

            await self.worker.call(
                stop_, DEFAULT_TIMEOUT_S + 5.0, "stopping acquisition", self._map_error
            )
        elif thread is not None:
            await asyncio.get_running_loop().run_in_executor(None, thread.join, 5.0)

    @property
    def lost(self) -> int:
        """Frames produced but not delivered: SDK failed buffers and underruns, host overruns."""
        return (
            max(self.sdk_failed, self.incomplete)
            + self.sdk_underruns
            + self.overruns
            + self.missed_triggers
        )

    async def grab_one(self, timeout: float) -> GrabbedFrame:
        """One frame outside a running acquisition (software trigger when so configured)."""
        cam = self.require()
        pylon = self._pylon

        def shoot() -> GrabbedFrame:
            cam.StartGrabbingMax(1, pylon.GrabStrategy_OneByOne)
            try:
                if self.cfg.trigger == "software":
                    if not cam.WaitForFrameTriggerReady(
                        int(timeout * 1000), pylon.TimeoutHandling_Return
                    ):
                        raise DeviceTimeout(self.name, "camera not ready for a software trigger")
                    cam.ExecuteSoftwareTrigger()
                res = cam.RetrieveResult(int(timeout * 1000), pylon.TimeoutHandling_ThrowException)
                try:
                    if not res.GrabSucceeded():
                        self.incomplete += 1
                        raise DeviceFault(
                            self.name,
                            f"incomplete frame: {res.ErrorDescription} (error 0x{res.ErrorCode:x})",
                        )
                    return GrabbedFrame(
                        int(res.BlockID), int(res.TimeStamp), time.monotonic(), res.GetArray()
                    )
                finally:
                    res.Release()
            finally:
                cam.StopGrabbing()

        return await self.worker.call(shoot, timeout + 2.0, "grabbing a frame", self._map_error)

    # ------------------------------------------------------------------ health / close
    def health_blocking(self) -> DeviceHealth:
        cam = self.cam
        if cam is None:
            return DeviceHealth(False, "not connected")
        if cam.IsCameraDeviceRemoved():
            return DeviceHealth(
                False, "camera removed (cable, power or link lost)", {"link": "removed"}
            )
        if not cam.IsOpen():
            return DeviceHealth(False, "camera not open", {"link": "closed"})
        values: dict[str, Any] = {"link": "open"}
        temp = self._read(cam, "DeviceTemperature")
        if temp is None:
            values["temperature_c"] = (
                None  # the node map has none (pylon's emulation has the selector only)
            )
        else:
            values["temperature_c"] = float(temp)
            state = self._read(cam, "TemperatureState")
            if state is not None:
                values["temperature_state"] = state
                if state not in ("Ok", "OK"):
                    return DeviceHealth(False, f"temperature {state} ({temp:.1f} C)", values)
        speed = self._read(cam, "DeviceLinkSpeed") or self._read(cam, "GevLinkSpeed")
        if speed is not None:
            values["link_speed"] = speed
        values["lost_frames"] = self.lost
        return DeviceHealth(True, "", values)

    async def health(self) -> DeviceHealth:
        if self.cam is None:
            return DeviceHealth(False, "not connected")
        try:
            return await self.worker.call(
                self.health_blocking, DEFAULT_TIMEOUT_S, "reading health", self._map_error
            )
        except DeviceError as e:
            return DeviceHealth(False, e.detail)

    async def close_camera(self) -> None:
        await self.stop_quietly()
        cam, self.cam = self.cam, None
        if cam is not None:
            try:
                await self.worker.call(cam.Close, DEFAULT_TIMEOUT_S, "closing the pylon camera")
            except Exception:  # noqa: BLE001 - closing never raises
                pass

    async def stop_quietly(self) -> None:
        try:
            await self.stop()
        except Exception:  # noqa: BLE001
            pass

    async def close(self) -> None:
        await self.close_camera()
        self.worker.shutdown()

    def describe(self) -> dict[str, Any]:
        return {
            **self.identity,
            "pixel_format": self.cfg.pixel_format,
            "roi": [self.cfg.offset_x, self.cfg.offset_y, self.width, self.height],
            "trigger": self.cfg.trigger,
            "timestamp_source": self.timestamp_source,
            "losses": {
                "sdk_failed_buffers": self.sdk_failed,
                "incomplete": self.incomplete,
                "sdk_underruns": self.sdk_underruns,
                "host_overruns": self.overruns,
                "missed_triggers": self.missed_triggers,
            },
            "timestamp_tick_hz": self.tick_hz,
            "test_image": self.cfg.test_image,
            **({"not_the_scene": self.not_the_scene} if self.not_the_scene else {}),
        }

    @property
    def not_the_scene(self) -> str:
        """Why the frames do not show the scene ('' when they do)."""
        if self.cfg.emulation:
            return (
                f"pylon camera emulation ({self.cfg.test_image or 'its default test image'}), not a camera: "
                f"the products are not of a plant"
            )
        if self.cfg.test_image not in (None, "Off"):
            return f"the camera's test image {self.cfg.test_image}: the products are not of a plant"
        return ""


def _as_uint16(image: NDArray) -> NDArray[np.uint16]:
    """MonoN frames as uint16 DN (pypylon unpacks Mono10/12 into uint16, Mono8 is uint8)."""
    return image if image.dtype == np.uint16 else image.astype(np.uint16)


# ------------------------------------------------------------------------------ line camera
class _OnGrabber:
    """A camera device whose connection, closing and health are its :class:`PylonGrabber`'s."""

    grabber: PylonGrabber

    async def connect(self, timeout: float = DEFAULT_TIMEOUT_S) -> None:
        await self.grabber.open(timeout)

    async def close(self) -> None:
        await self.grabber.close()

    async def health(self) -> DeviceHealth:
        return await self.grabber.health()


class PylonLineCamera(_OnGrabber, LineScanCamera):
    """A pushbroom spectral camera on pylon: each frame is bands rows x pixels columns, one
    line of the scan; free-running at ``frame_rate_hz`` or triggered by the stage (``line``)."""

    def __init__(self, name: str, cfg) -> None:  # cfg: PylonLineCameraConfig
        super().__init__(name)
        self.cfg = cfg
        self.pixels = cfg.pixels
        bands = cfg.bands.count
        self.wavelengths_nm = (
            load_wavelengths(cfg.wavelengths_file, bands)
            if cfg.wavelengths_file
            else cfg.bands.wavelengths()
        )
        self.max_dn = (1 << cfg.bit_depth) - 1
        self.frame_rate_hz = cfg.frame_rate_hz
        self.integration_ms = cfg.integration_ms
        rate = (
            cfg.frame_rate_hz if cfg.trigger != "line" else None
        )  # a line trigger: the stage sets the rate
        self.grabber = PylonGrabber(
            name, cfg, cfg.pixels, bands, rate, cfg.integration_ms, cfg.buffer_lines
        )
        self._next_index = (
            0  # line indices keep increasing across acquisitions (block ids restart at 0)
        )
        self._base = 0

    async def describe(self) -> dict[str, Any]:
        return {
            "model": f"pylon pushbroom camera ({self.grabber.identity.get('model', '?')})",
            **self.grabber.describe(),
            "pixels": self.pixels,
            "bands": len(self.wavelengths_nm),
            "wavelengths_nm": self.wavelengths_nm.tolist(),
            "wavelengths_source": self.cfg.wavelengths_file or "config bands",
            "bit_depth": self.cfg.bit_depth,
            "frame_rate_hz": self.frame_rate_hz,
            "integration_ms": self.integration_ms,
        }

    async def configure(self, frame_rate_hz: float, integration_ms: float) -> None:
        if integration_ms > 1000.0 / frame_rate_hz:
            raise DeviceFault(
                self.name,
                f"integration {integration_ms} ms exceeds the frame period at {frame_rate_hz} Hz",
            )
        await self.grabber.reconfigure(
            frame_rate_hz if self.cfg.trigger != "line" else None, integration_ms
        )
        self.frame_rate_hz, self.integration_ms = frame_rate_hz, integration_ms

    async def start(self) -> None:
        if self.grabber._thread is None:
            self._base = self._next_index
        await self.grabber.start()

    async def stop(self) -> None:
        await self.grabber.stop()

    @property
    def dropped_lines(self) -> int:
        return self.grabber.lost

    async def lines(self, timeout: float = 1.0) -> AsyncIterator[LineFrame]:
        g = self.grabber
        while True:
            frame = await g.next_frame(timeout)
            if frame.image.shape != (len(self.wavelengths_nm), self.pixels):
                raise DeviceFault(
                    self.name,
                    f"frame is {frame.image.shape[1]} x {frame.image.shape[0]}, expected "
                    f"{self.pixels} pixels x {len(self.wavelengths_nm)} bands",
                )
            data = np.ascontiguousarray(_as_uint16(frame.image).T)
            sat = float(np.count_nonzero(data >= self.max_dn)) / data.size
            index = self._base + frame.block_id
            self._next_index = index + 1
            yield LineFrame(
                index, g.host_stamp_ns(frame), data, self.integration_ms, saturated_fraction=sat
            )


# ------------------------------------------------------------------------------ snapshot camera
class PylonSnapshotCamera(_OnGrabber, SnapshotCamera):
    """A snapshot mosaic camera on pylon: one frame per capture (software trigger, or a free-run
    frame), unpacked with :func:`drivers.vendor.demosaic_snapshot`."""

    def __init__(self, name: str, cfg) -> None:  # cfg: PylonSnapshotConfig
        super().__init__(name)
        self.cfg = cfg
        self.wavelengths_nm = cfg.bands.wavelengths()
        self.intrinsics = cfg.intrinsics.to_intrinsics()
        self.pattern = cfg.mosaic
        self.max_dn = (1 << cfg.bit_depth) - 1
        self.grabber = PylonGrabber(
            name,
            cfg,
            self.intrinsics.width * self.pattern,
            self.intrinsics.height * self.pattern,
            None,
            cfg.integration_ms,
            2,
        )
        self._seq = 0

    async def describe(self) -> dict[str, Any]:
        return {
            "model": f"pylon snapshot mosaic camera ({self.grabber.identity.get('model', '?')})",
            **self.grabber.describe(),
            "bands": len(self.wavelengths_nm),
            "mosaic": self.pattern,
            "wavelengths_nm": self.wavelengths_nm.tolist(),
            "bit_depth": self.cfg.bit_depth,
        }

    async def capture(
        self, integration_ms: float, timeout: float = DEFAULT_TIMEOUT_S
    ) -> SnapshotFrame:
        g = self.grabber
        if not math.isclose(integration_ms, g.exposure_ms):
            await g.reconfigure(None, integration_ms)
        frame = await g.grab_one(timeout + integration_ms / 1000.0)
        cube = demosaic_snapshot(
            _as_uint16(frame.image), self.pattern, self.intrinsics.height, self.intrinsics.width
        )
        self._seq += 1
        return SnapshotFrame(
            np.ascontiguousarray(cube),
            self.wavelengths_nm,
            self.intrinsics,
            g.host_stamp_ns(frame),
            integration_ms,
            self._seq,
        )
