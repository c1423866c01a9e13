"""The ``web:``, ``foxglove:`` and ``alerts:`` sections of a station file (all optional): part of
the station file model (:mod:`plantfuse_station.config`), read by the monitor
(:mod:`plantfuse_station.monitor`)."""

from __future__ import annotations

import ipaddress
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def is_loopback(host: str) -> bool:
    if host in ("localhost", "ip6-localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class WebConfig(_Strict):
    """The status web page. Read-only unless a ``control_token`` is set."""

    enabled: bool = Field(default=True, description="serve the page when the section is present")
    host: str = "127.0.0.1"
    port: int = Field(default=8780, ge=0, le=65535)
    token: str | None = Field(
        default=None,
        min_length=16,
        description="needed to read anything; required to bind other than loopback",
    )
    control_token: str | None = Field(
        default=None,
        min_length=16,
        description="needed for control actions (capture, cancel); none: read-only",
    )
    captures_listed: int = Field(default=50, ge=1, le=1000)
    refresh_s: float = Field(
        default=1.0, gt=0, le=60, description="how often the status page refreshes itself"
    )


class FoxgloveConfig(_Strict):
    """The Foxglove WebSocket live stream: bounded bandwidth, never back-pressure on the recorder."""

    enabled: bool = True
    host: str = "127.0.0.1"
    port: int = Field(default=8765, ge=0, le=65535)
    line_rate_hz: float = Field(
        default=10.0, gt=0, le=1000, description="live line images sent per second"
    )
    line_decimation: int = Field(
        default=2, ge=1, le=64, description="keep every n-th pixel and band of a line"
    )
    waterfall_lines: int = Field(
        default=200, ge=8, le=4096, description="rows of the scrolling waterfall"
    )
    waterfall_rate_hz: float = Field(default=2.0, gt=0, le=100)
    depth_rate_hz: float = Field(default=2.0, gt=0, le=100)
    pose_rate_hz: float = Field(default=20.0, gt=0, le=1000)
    cloud_max_points: int = Field(default=200_000, ge=1000)
    queue_messages: int = Field(
        default=256, ge=8, description="hand-over queue to the bridge thread (oldest dropped)"
    )
    client_backlog: int = Field(
        default=64, ge=4, description="messages buffered per client (oldest dropped)"
    )


class WebhookTarget(_Strict):
    url: str = Field(pattern=r"^https?://")
    timeout_s: float = Field(default=5.0, gt=0, le=60)


class SmtpTarget(_Strict):
    host: str
    port: int = Field(default=25, ge=1, le=65535)
    sender: str = Field(pattern=r"^[^@\s]+@[^@\s]+$")
    to: list[str] = Field(min_length=1)
    starttls: bool = False
    username: str | None = None
    password: str | None = None
    timeout_s: float = Field(default=10.0, gt=0, le=120)


class AlertsConfig(_Strict):
    """Who hears of a failed, aborted or unsafe capture, a device waiting too long, or a low disk."""

    webhooks: list[WebhookTarget] = []
    email: SmtpTarget | None = None
    min_interval_s: float = Field(
        default=900.0, ge=0, description="at most one alert per kind in this interval"
    )
    low_disk_captures: int = Field(
        default=3, ge=0, description="alert when fewer captures than this still fit"
    )
    disk_check_s: float = Field(default=60.0, gt=0)
    on: list[
        Literal["failed", "aborted", "unsafe", "refused", "incomplete", "waiting", "low_disk"]
    ] = ["failed", "aborted", "unsafe", "refused", "waiting", "low_disk"]
