"""How ``hil`` finds a simulator without importing one by name.

``firmware_sim`` registers itself under the ``hil.simulators`` entry-point
group; a real-rig install can leave it out and every command that needs no
simulator still works.
"""

from __future__ import annotations

from collections.abc import Sequence
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, Any, Protocol

from .config import RobotConfig
from .errors import HilError

if TYPE_CHECKING:
    from .runconfig import RunConfig


class PlantLike(Protocol):
    """The part of a simulated plant the host-side experiment drives."""

    q: list[float]
    dq: list[float]
    tau: list[float]

    def reset(self, q0: Sequence[float], dq0: Sequence[float] | None = None) -> None: ...
    def apply(self, u: Sequence[float]) -> None: ...
    def advance(self, dt: float) -> None: ...
    def positions(self) -> list[float]: ...


class SimNodeLike(Protocol):
    """A simulated drive node serving a bus (``firmware_sim.node.SimNode``)."""

    plant: Any
    drives: Any

    def run(self) -> None: ...
    def stop(self) -> None: ...
    def attach_inline(self) -> None: ...


class SimulatorPlugin(Protocol):
    def make_plant(self, robot: RobotConfig) -> PlantLike: ...
    def make_node(self, cfg: RunConfig, bus: Any, lockstep: bool | None = None) -> SimNodeLike: ...


def load_simulator(name: str = "default") -> SimulatorPlugin:
    eps = [ep for ep in entry_points(group="hil.simulators") if ep.name == name]
    if not eps:
        raise HilError(
            f"no simulator {name!r} is installed (install this project with its firmware_sim "
            "package: pip install -e .)"
        )
    plugin: SimulatorPlugin = eps[0].load()
    return plugin
