"""A lamp whose relay contact welded closed, for the lamp-sensing fault tests: its state read-back
follows the commands while the lamp stays lit."""

from __future__ import annotations

from drivers.base import Light


class WeldedLight(Light):
    """A relay board whose state byte follows the commands while the contact stays closed."""

    def __init__(self, inner) -> None:
        super().__init__(inner.name)
        self.inner = inner
        self.commanded = False

    async def connect(self, timeout: float = 5.0) -> None:
        await self.inner.connect(timeout)
        self.inner.world.lamps[self.name].on = True  # welded during the last capture

    async def close(self) -> None:
        await self.inner.close()

    async def describe(self):
        return await self.inner.describe()

    async def set_on(self, on: bool, timeout: float = 2.0) -> None:
        self.commanded = on
        if on:
            await self.inner.set_on(True)

    async def is_on(self, timeout: float = 2.0) -> bool:
        return self.commanded

    async def make_safe(self) -> None:
        self.commanded = False
