"""Put every device in its safe state, and make sure it got there.

After any fault the station must end with the stage stopped and every lamp off (a lamp left
burning over a plant for a night cooks it). Like Bluesky's RunEngine, which stops every device
it touched on abort whatever went wrong, this calls ``make_safe`` on *every* device, each in
its own task so a dead relay's retries never delay stopping the stage. Unlike a single attempt,
it then verifies by read-back (lamp ``is_on`` is False, stage ``is_moving`` is False once it has
decelerated) and retries a device that failed or did not verify, with exponential back-off,
reconnecting first when the link itself was lost (a USB serial adapter that re-enumerates).
It never raises: the result lists what was retried and what is still unsafe.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass, field

from drivers.base import Device, Light, LinearStage
from drivers.errors import DeviceDisconnected
from drivers.aio import wait_for

from plantfuse_station.acquisition.retry import RetryPolicy, reconnect

log = logging.getLogger(__name__)

ATTEMPTS = 6
FIRST_BACKOFF_S = 0.2  # then 0.4, 0.8, 1.6, 3.2: a re-enumerating USB adapter is back within ~5 s
SAFE_POLICY = RetryPolicy(
    attempts=ATTEMPTS, first_backoff_s=FIRST_BACKOFF_S, factor=2.0, max_backoff_s=3.2
)
CALL_TIMEOUT_S = 5.0
STAGE_SETTLE_S = 3.0  # deceleration to rest after stop (50 mm/s at 200 mm/s^2 takes 0.25 s)


@dataclass
class SafeResult:
    """Per device: attempts needed, the errors met, and whether it ended safe."""

    attempts: dict[str, int] = field(default_factory=dict)
    errors: dict[str, list[str]] = field(default_factory=dict)
    unsafe: list[str] = field(default_factory=list)

    def messages(self) -> list[str]:
        """One line per device that needed more than one attempt or is still unsafe."""
        out = []
        for name, errs in self.errors.items():
            if name in self.unsafe:
                out.append(f"{name}: NOT SAFE after {self.attempts[name]} attempt(s): {errs[-1]}")
            elif errs:
                out.append(
                    f"{name}: safe after {self.attempts[name]} attempt(s) (first error: {errs[0]})"
                )
        return out


async def _verify(dev: Device) -> str:
    """'' if the device reads back safe, else what is wrong."""
    if isinstance(dev, Light):
        if await wait_for(dev.is_on(), CALL_TIMEOUT_S):
            return "read-back: lamp still on"
    elif isinstance(dev, LinearStage):
        try:
            await wait_for(
                dev.wait_idle(timeout=STAGE_SETTLE_S, poll_s=0.05), STAGE_SETTLE_S + CALL_TIMEOUT_S
            )
        except asyncio.TimeoutError:
            return "read-back: stage still moving"
    return ""


async def _safe_one(dev: Device, result: SafeResult, policy: RetryPolicy) -> None:
    errors: list[str] = []
    attempts = policy.attempts
    for attempt in range(1, attempts + 1):
        result.attempts[dev.name] = attempt
        try:
            await wait_for(dev.make_safe(), CALL_TIMEOUT_S)
            problem = await _verify(dev)
            if not problem:
                break
            errors.append(problem)
        except asyncio.CancelledError:
            raise
        except asyncio.TimeoutError:
            errors.append(f"TimeoutError: make_safe did not return within {CALL_TIMEOUT_S:.0f} s")
        except DeviceDisconnected as e:
            errors.append(f"{type(e).__name__}: {e}")
            try:
                await wait_for(reconnect(dev), CALL_TIMEOUT_S)
            except Exception as e2:  # noqa: BLE001 - next attempt after the back-off
                errors.append(f"reconnect: {type(e2).__name__}: {e2}")
        except Exception as e:  # noqa: BLE001 - every failure is retried
            errors.append(f"{type(e).__name__}: {e}")
        if attempt == attempts:
            result.unsafe.append(dev.name)
            log.error("%s: NOT SAFE after %d attempts: %s", dev.name, attempts, errors[-1])
            break
        await asyncio.sleep(policy.delay_s(attempt))
    if errors:
        result.errors[dev.name] = errors


async def make_safe_all(
    devices: dict[str, Device] | list[Device],
    *,
    attempts: int = ATTEMPTS,
    first_backoff_s: float = FIRST_BACKOFF_S,
) -> SafeResult:
    """Make every device safe concurrently, verify, retry with back-off (:data:`SAFE_POLICY`,
    or ``attempts``/``first_backoff_s`` in its place); never raises (but is cancellable). See the
    module docstring."""
    devs = list(devices.values()) if isinstance(devices, dict) else list(devices)
    policy = (
        SAFE_POLICY
        if (attempts, first_backoff_s) == (ATTEMPTS, FIRST_BACKOFF_S)
        else RetryPolicy(
            attempts=attempts,
            first_backoff_s=first_backoff_s,
            factor=2.0,
            max_backoff_s=float("inf"),
        )
    )
    result = SafeResult()
    await asyncio.gather(*(_safe_one(d, result, policy) for d in devs))
    return result


__all__ = ["make_safe_all", "SafeResult", "ATTEMPTS", "FIRST_BACKOFF_S", "SAFE_POLICY"]
