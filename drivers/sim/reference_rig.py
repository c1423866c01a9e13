"""The simulated hemisphere reference rig (001_..., Experimental setup): the
:class:`plantfuse_station.acquisition.reference_capture.ReferenceRig` of a simulated station."""

from __future__ import annotations

from typing import Any


class SimReferenceRig:
    """The simulated rig: :meth:`drivers.sim.world.SimWorld.set_reference_rig_position`."""

    def __init__(self, world: Any) -> None:
        self.world = world
        self.positions = int(world.sim_config.reference_rig_positions)

    async def move_to(self, index: int) -> dict[str, Any]:
        return self.world.set_reference_rig_position(index)
