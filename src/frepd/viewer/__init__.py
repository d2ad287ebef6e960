"""Interactive browser viewer: a simulation thread, a tessellation thread and a viser server
that shows the deformed free-form surface live and lets the user grab and drag it."""

from frepd.viewer.loop import LatestSlot, SimFrame, SimulationLoop, SurfaceMesh, SurfaceMesher, measure_rate
from frepd.viewer.server import Viewer

__all__ = ["LatestSlot", "SimFrame", "SimulationLoop", "SurfaceMesh", "SurfaceMesher", "Viewer", "measure_rate"]
