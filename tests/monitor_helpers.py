"""Run a daemon on a background thread (its own loop) for the monitor tests and benchmark."""

from __future__ import annotations

import asyncio
import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from drivers.sim.timeloop import VirtualTimeLoop
from plantfuse_station.operation.daemon import Daemon


class DaemonThread:
    def __init__(
        self, cfg, out: Path, observers: list, *, virtual: bool = True, socket: Path | None = None
    ) -> None:
        self.daemon = Daemon(
            cfg, None, out_dir=out, socket=socket or (out / "ctl.sock"), observers=observers
        )
        self.virtual = virtual
        self.loop: asyncio.AbstractEventLoop | None = None
        self.code: int | None = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="daemon", daemon=True)

    def _main(self) -> None:
        self.loop = VirtualTimeLoop(realtime=not self.virtual)
        try:
            self.code = self.loop.run_until_complete(self.daemon.run())
        except BaseException as e:  # noqa: BLE001
            self.error = e
        finally:
            pending = [t for t in asyncio.all_tasks(self.loop) if not t.done()]
            for t in pending:
                t.cancel()
            if pending:
                self.loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
            self.loop.close()

    def __enter__(self) -> DaemonThread:
        self._thread.start()
        deadline = time.monotonic() + 30
        while self.daemon.state in ("starting",) and time.monotonic() < deadline:
            if self.error is not None:
                raise self.error
            time.sleep(0.02)
        if self.error is not None:
            raise self.error
        return self

    def capture(
        self, plant: str, wait: bool = True, timeout: float = 120.0
    ) -> dict[str, Any] | None:
        assert self.loop is not None
        fut = asyncio.run_coroutine_threadsafe(
            self.daemon._dispatch({"cmd": "capture", "plant_id": plant}), self.loop
        )
        return fut.result(timeout) if wait else None

    def stop(self) -> None:
        if self.loop is not None and self._thread.is_alive():
            self.loop.call_soon_threadsafe(self.daemon._request_stop, "test done", True)
            self._thread.join(60)

    def __exit__(self, *exc) -> None:
        self.stop()


def add_traits(
    products_dir: Path, plant_id: str, capture_id: str, scale: float, quantity: str = "reflectance"
) -> None:
    """Give a real capture's products folder a traits.json as the traits stage writes it
    (processing/trait_products's layout), with leaf spectra of a green leaf."""
    from processing.trait_products import write_leaf_traits
    from processing.traits import LeafTraits

    wl = np.linspace(400, 1000, 61)
    red_edge = 1 / (1 + np.exp(-(wl - 715) / 12))
    leaves = []
    for k in range(3):
        spec = (
            0.05 + (0.45 + 0.02 * k) * scale * red_edge + 0.05 * np.exp(-(((wl - 550) / 30) ** 2))
        )
        leaves.append(
            LeafTraits(
                k + 1,
                400 + 10 * k,
                10.0 * scale + k,
                10.5 * scale + k,
                30.0 + 5 * k + scale,
                [0.0, 0.0, 1.0],
                [0.0, 0.0, 0.0],
                0.7,
                spec.tolist(),
            )
        )
    products_dir.mkdir(parents=True, exist_ok=True)
    write_leaf_traits(
        products_dir,
        "traits",
        leaves,
        wl,
        capture_id=capture_id,
        plant_id=plant_id,
        view=0,
        quantity=quantity,
    )
    pj = products_dir / "products.json"
    doc = json.loads(pj.read_text()) if pj.exists() else {}
    doc.setdefault("files", {})["traits_json"] = str(products_dir / "traits.json")
    pj.write_text(json.dumps(doc))
