"""Build the daemon's observers from the station file and the ``--web``/``--foxglove`` options."""

from __future__ import annotations

from typing import Any

from plantfuse_station.monitor_config import AlertsConfig, FoxgloveConfig, WebConfig
from plantfuse_station.operation.observer import DaemonObserver


def build_observers(
    cfg: Any, *, web: str | None = None, foxglove: str | None = None
) -> list[DaemonObserver]:
    """The web page, the Foxglove bridge and the alerts the station asks for; raises ValueError
    (one line naming the option) for a bad ``HOST:PORT`` or an unsafe web setting."""
    from plantfuse_station.monitor.web import WebServer, check_web_config, parse_host_port

    out: list[DaemonObserver] = []
    wcfg: WebConfig | None = cfg.web if cfg.web is not None and cfg.web.enabled else None
    if web is not None:
        host, port = parse_host_port(web, (wcfg or WebConfig()).port)
        wcfg = (wcfg or WebConfig()).model_copy(update={"host": host, "port": port})
    if wcfg is not None:
        check_web_config(wcfg)
        out.append(WebServer(wcfg))
    fcfg: FoxgloveConfig | None = (
        cfg.foxglove if cfg.foxglove is not None and cfg.foxglove.enabled else None
    )
    if foxglove is not None:
        host, port = parse_host_port(foxglove, (fcfg or FoxgloveConfig()).port)
        fcfg = (fcfg or FoxgloveConfig()).model_copy(update={"host": host, "port": port})
    if fcfg is not None:
        from plantfuse_station.monitor.foxglove_bridge import FoxgloveBridge

        out.append(FoxgloveBridge(fcfg))
    acfg: AlertsConfig | None = cfg.alerts
    if acfg is not None and (acfg.webhooks or acfg.email is not None):
        from plantfuse_station.monitor.alerts import Alerts

        out.append(Alerts(acfg))
    return out
