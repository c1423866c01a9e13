"""``plantfuse devices check``: exercise every device of a station once, the day it is wired up.

Connect each device and show its identity and health; jog the stage 1 mm and back (measured);
switch each lamp on and off and read it back; grab a frame per camera with its timing and
saturation; a depth frame with its valid fraction. Whatever happens, the station is left safe
(``Station.make_safe``: lamps off, stage stopped) and that is checked and reported too. What the
figures mean (ok, WARN or FAIL, and why) is ``device_verdicts``.
"""

from __future__ import annotations

import functools
import time
from dataclasses import asdict, dataclass
from typing import Any, Awaitable, Callable

import numpy as np

from plantfuse_station.config import StationConfig
from plantfuse_station.acquisition.device_verdicts import (
    Status,
    Verdict,
    format_values,
    judge_line_rate,
    judge_temperatures,
    judge_timestamp_source,
)
from plantfuse_station.acquisition.station import Station, build_station
from drivers.aio import wait_for

JOG_MM = 1.0
JOG_TOLERANCE_MM = 0.05
IDENTITY_KEYS = (
    "model",
    "vendor",
    "serial_number",
    "user_id",
    "name",
    "firmware",
    "firmware_version",
    "board_serial",
    "port",
    "device_class",
    "source",
)


@dataclass
class CheckResult:
    """One row of the check: ``ok`` is false only on FAIL; ``status`` is ok, warn or fail."""

    device: str
    check: str
    ok: bool
    detail: str = ""
    seconds: float = 0.0
    status: Status | None = None

    def __post_init__(self) -> None:
        if self.status is None:
            self.status = "ok" if self.ok else "fail"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _identity(desc: dict[str, Any]) -> str:
    parts = [f"{k} {desc[k]}" for k in IDENTITY_KEYS if desc.get(k) not in (None, "")]
    return ", ".join(parts) or "(no identity reported)"


class DeviceCheck:
    def __init__(self, station: Station, timeout_s: float = 10.0) -> None:
        self.station = station
        self.cfg: StationConfig = station.config
        self.timeout_s = timeout_s
        self.results: list[CheckResult] = []
        self.connected: set[str] = set()

    async def _step(
        self, device: str, check: str, fn: Callable[[], Awaitable[str | Verdict]]
    ) -> bool:
        t0 = time.monotonic()
        try:
            got = await wait_for(fn(), self.timeout_s + 30.0)
            v = got if isinstance(got, Verdict) else Verdict(got)
            self.results.append(
                CheckResult(
                    device, check, v.status != "fail", v.text(), time.monotonic() - t0, v.status
                )
            )
            return v.status != "fail"
        except Exception as e:  # noqa: BLE001 - every failure is a row of the table
            self.results.append(
                CheckResult(device, check, False, f"{type(e).__name__}: {e}", time.monotonic() - t0)
            )
            return False

    async def run(self) -> list[CheckResult]:
        st = self.station
        try:
            for name, dev in st.devices().items():

                async def connect(dev=dev) -> str:
                    await dev.connect(self.timeout_s)
                    return _identity(await dev.describe())

                if await self._step(name, "connect", connect):
                    self.connected.add(name)

                    async def health(dev=dev, name=name) -> Verdict:
                        h = await dev.health()
                        if not h.ok:
                            raise RuntimeError(h.detail or "unhealthy")
                        values = {
                            k: v for k, v in h.values.items() if not (h.detail and k == "warnings")
                        }
                        shown = ", ".join(x for x in (h.detail, format_values(values)) if x) or "ok"
                        limits = getattr(
                            getattr(self.cfg.devices, name, None), "temperature_range_c", None
                        )
                        return Verdict(shown).add(judge_temperatures(h.values, limits))

                    await self._step(name, "health", health)
            if st.stage is not None and st.stage.name in self.connected:
                await self._step(st.stage.name, f"jog {JOG_MM:g} mm and back", self._jog)
            for light in st.lights:
                if light.name in self.connected:
                    await self._step(
                        light.name,
                        "switch on, read back",
                        functools.partial(self._lamp, light, True),
                    )
                    await self._step(
                        light.name,
                        "switch off, read back",
                        functools.partial(self._lamp, light, False),
                    )
            if st.line_camera is not None and st.line_camera.name in self.connected:
                await self._step(st.line_camera.name, "grab lines", self._lines)
            if st.snapshot_camera is not None and st.snapshot_camera.name in self.connected:
                await self._step(st.snapshot_camera.name, "grab a frame", self._snapshot)
            if st.depth.name in self.connected:
                await self._step(st.depth.name, "grab a frame", self._depth)
        finally:
            await self._leave_safe()
        return self.results

    async def _jog(self) -> str:
        stage = self.station.stage
        assert stage is not None
        lo, hi = stage.travel_mm
        x0, _ = await stage.position()
        target = x0 + JOG_MM if x0 + JOG_MM <= hi else x0 - JOG_MM
        speed = min(5.0, getattr(self.cfg.devices.stage, "max_speed_mm_s", 5.0))
        await stage.move_to(target, speed_mm_s=speed, wait=True, timeout=self.timeout_s)
        x1, _ = await stage.position()
        await stage.move_to(x0, speed_mm_s=speed, wait=True, timeout=self.timeout_s)
        x2, _ = await stage.position()
        moved, back = x1 - x0, x2 - x0
        if abs(abs(moved) - JOG_MM) > JOG_TOLERANCE_MM or abs(back) > JOG_TOLERANCE_MM:
            raise RuntimeError(
                f"commanded {target - x0:+.3f} mm, moved {moved:+.3f} mm; back at {back:+.3f} mm"
            )
        return f"from {x0:.3f} mm: moved {moved:+.3f} mm, back within {abs(back):.3f} mm (travel {lo:g}..{hi:g})"

    async def _lamp(self, light, on: bool) -> str:
        await light.set_on(on)
        state = await light.is_on()
        if state != on:
            raise RuntimeError(
                f"switched {'on' if on else 'off'}, reads back {'on' if state else 'off'}"
            )
        return f"reads back {'on' if on else 'off'} (the board's relay state, not the light: docs/hardware.md)"

    async def _lines(self) -> Verdict:
        cam = self.station.line_camera
        lc = self.cfg.devices.line_camera
        assert cam is not None and lc is not None
        await cam.configure(lc.frame_rate_hz, lc.integration_ms)
        t0 = time.monotonic()
        await cam.start()
        stamps, indices, first, sat, peak = [], [], None, 0.0, 0
        dropped0 = cam.dropped_lines
        try:
            async for line in cam.lines(timeout=max(2.0, 20.0 / lc.frame_rate_hz)):
                first = first if first is not None else time.monotonic() - t0
                stamps.append(line.timestamp_ns)
                indices.append(line.index)
                sat = max(sat, line.saturated_fraction)
                peak = max(peak, int(line.data.max()))
                if len(stamps) >= 30:
                    break
        finally:
            await cam.stop()
        span_ns = stamps[-1] - stamps[0] if len(stamps) > 1 else 0
        rate = (len(stamps) - 1) / (span_ns / 1e9) if span_ns > 0 else 0.0
        if first is None:
            raise RuntimeError("no line arrived")
        gaps = (
            int(np.sum(np.maximum(np.diff(np.asarray(indices, np.int64)) - 1, 0)))
            if len(indices) > 1
            else 0
        )
        lost = max(cam.dropped_lines - dropped0, gaps)
        v = Verdict(
            f"first line after {first * 1000:.0f} ms, {rate:.1f} lines/s over {len(stamps)} (configured "
            f"{lc.frame_rate_hz:g}), lost {lost}, peak {peak} of {cam.max_dn} DN, saturated {sat:.1%}"
        )
        v.add(judge_line_rate(rate, lc.frame_rate_hz, lost, len(stamps)))
        return v.add(await self._timestamps(cam))

    async def _timestamps(self, dev) -> Verdict:
        """Where the device's timestamps come from (reported by the driver once it has grabbed)."""
        try:
            desc = await dev.describe()
        except Exception as e:  # noqa: BLE001 - a description is a courtesy; the grab itself passed
            return Verdict(
                "", warnings=[f"timestamps: could not read the source ({type(e).__name__}: {e})"]
            )
        source = desc.get("timestamp_source") or desc.get("timestamp_domain")
        return judge_timestamp_source(str(source) if source else None)

    async def _snapshot(self) -> Verdict:
        cam = self.station.snapshot_camera
        sc = self.cfg.devices.snapshot_camera
        assert cam is not None and sc is not None
        t0 = time.monotonic()
        frame = await cam.capture(sc.integration_ms, timeout=self.timeout_s)
        dt = time.monotonic() - t0
        max_dn = (1 << sc.bit_depth) - 1
        sat = float(np.count_nonzero(frame.cube >= max_dn)) / frame.cube.size
        v = Verdict(
            f"{frame.cube.shape[1]} x {frame.cube.shape[0]} x {frame.cube.shape[2]} bands in "
            f"{dt * 1000:.0f} ms, peak {int(frame.cube.max())} of {max_dn} DN, saturated {sat:.1%}"
        )
        return v.add(await self._timestamps(cam))

    async def _depth(self) -> Verdict:
        t0 = time.monotonic()
        frame = await self.station.depth.capture(timeout=self.timeout_s)
        dt = time.monotonic() - t0
        z = frame.depth_mm[np.isfinite(frame.depth_mm)]
        rng = f", {np.percentile(z, 5):.0f}..{np.percentile(z, 95):.0f} mm" if z.size else ""
        v = Verdict(
            f"{frame.depth_mm.shape[1]} x {frame.depth_mm.shape[0]} in {dt * 1000:.0f} ms, "
            f"valid {frame.valid_fraction:.1%}{rng}"
            + (", with colour" if frame.color is not None else "")
        )
        return v.add(await self._timestamps(self.station.depth))

    async def _leave_safe(self) -> None:
        st = self.station
        t0 = time.monotonic()
        problems = await st.make_safe()
        lamps_on = []
        for light in st.lights:
            if light.name in self.connected:
                try:
                    if await light.is_on():
                        lamps_on.append(light.name)
                except Exception as e:  # noqa: BLE001
                    problems.append(f"{light.name}: {e}")
        moving = False
        if st.stage is not None and st.stage.name in self.connected:
            try:
                moving = await st.stage.is_moving()
            except Exception as e:  # noqa: BLE001
                problems.append(f"{st.stage.name}: {e}")
        problems += [f"lamp {n} still on" for n in lamps_on] + (
            ["stage still moving"] if moving else []
        )
        self.results.append(
            CheckResult(
                "station",
                "left safe (lamps off, stage stopped)",
                not problems,
                "; ".join(problems) or "all lamps read off, stage stopped",
                time.monotonic() - t0,
            )
        )


async def check_station(cfg: StationConfig, timeout_s: float = 10.0) -> list[CheckResult]:
    station = build_station(cfg)
    try:
        return await DeviceCheck(station, timeout_s).run()
    finally:
        await station.close()
