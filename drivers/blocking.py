"""Blocking vendor/USB calls, kept off the event loop: one worker thread per device (SDK
handles are rarely thread-safe) and a timeout on every call.

On the virtual-time loop ``run_in_executor`` holds virtual time while the call runs
(:mod:`drivers.sim.timeloop`), so a timeout measures the call's real duration there too. A
call that times out keeps its worker thread busy until the SDK returns; the next call waits
behind it, so a hung SDK shows up as further timeouts rather than as concurrent use.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import importlib
from types import ModuleType
from typing import Any, Callable

from .errors import DeviceError, DeviceFault, DeviceTimeout, MissingDriverExtra
from .aio import wait_for


def require_module(device: str, module: str, extra: str) -> ModuleType:
    """Import ``module`` or raise :class:`MissingDriverExtra` naming the pyproject extra."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingDriverExtra(device, module, extra) from None


class BlockingWorker:
    def __init__(self, name: str) -> None:
        self.name = name
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None

    async def call(
        self,
        fn: Callable[[], Any],
        timeout: float,
        what: str,
        map_error: Callable[[Exception, str], Exception] | None = None,
    ) -> Any:
        if self._pool is None:
            self._pool = concurrent.futures.ThreadPoolExecutor(
                1, thread_name_prefix=f"dev-{self.name}"
            )
        loop = asyncio.get_running_loop()
        try:
            return await wait_for(loop.run_in_executor(self._pool, fn), timeout)
        except asyncio.TimeoutError:
            raise DeviceTimeout(self.name, f"{what} took longer than {timeout:.2f} s") from None
        except DeviceError:
            raise
        except Exception as e:  # noqa: BLE001 - SDK errors become typed device errors
            raise (
                map_error(e, what)
                if map_error
                else DeviceFault(self.name, f"{what}: {type(e).__name__}: {e}")
            ) from e

    def shutdown(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
