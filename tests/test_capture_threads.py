"""The viewer tessellates on a second thread while the simulation thread captures its step
graphs. Warp's capture state is global to the process: without the capture lock, the
tessellation's launches would be recorded into the solver's graph and its read-back refused
("cannot be recorded during CPU graph capture"). The test makes the tessellation start in the
middle of a capture, every time, instead of hoping for the race."""

import threading

import numpy as np
import warp as wp

from frepd.scene import SceneSim, load_scene
from frepd.viewer.loop import LatestSlot, LiveSurface, SimFrame, SurfaceMesher


def test_tessellation_started_during_a_capture_waits_for_it(monkeypatch):
    sim = SceneSim(load_scene("paper-test-1", {"simulation.frames": 1}), device="cpu")
    sim.step_frame()
    frame = SimFrame(number=1, time=sim.time, positions=sim.positions())
    mesher = SurfaceMesher(sim.objects, sim.object_ranges, LatestSlot(), level=3)
    expected = mesher.tessellate(frame).meshes
    started, finished = threading.Event(), threading.Event()
    outcome: dict = {"during_capture": []}
    mesh = LiveSurface.mesh

    def mesh_noting_captures(self, q):
        outcome["during_capture"].append(wp.get_device("cpu").is_capturing)
        return mesh(self, q)

    monkeypatch.setattr(LiveSurface, "mesh", mesh_noting_captures)

    def tessellate_when_told():
        started.wait(60)
        try:
            outcome["meshes"] = mesher.tessellate(frame).meshes
        except Exception as error:  # noqa: BLE001 (reported by the test)
            outcome["error"] = error
        finished.set()

    launch_step = sim.solver._launch_step

    def launch_step_then_let_the_other_thread_in(*args, **kwargs):
        launch_step(*args, **kwargs)
        if wp.get_device("cpu").is_capturing and not started.is_set():
            started.set()
            finished.wait(0.5)  # with the lock the tessellation cannot run before the capture ends

    sim.solver._launch_step = launch_step_then_let_the_other_thread_in
    thread = threading.Thread(target=tessellate_when_told)
    thread.start()
    for _ in range(2):  # the second frame's steps come with the same states again: captured
        sim.step_frame()
    started.set()
    thread.join(60)
    assert len(sim.solver.graphs) > 0, "no graph was captured"
    assert "error" not in outcome, f"tessellation failed: {outcome.get('error')!r}"
    assert not any(outcome["during_capture"]), "the tessellation's launches went into the solver's graph"
    for (v, f, n), (v0, f0, n0) in zip(outcome["meshes"], expected, strict=True):
        np.testing.assert_array_equal(f, f0)
        np.testing.assert_array_equal(v, v0)
        np.testing.assert_array_equal(n, n0)
    for _ in range(2):  # replayed graphs step as eager launches do
        sim.step_frame()
    eager = SceneSim(load_scene("paper-test-1", {"simulation.frames": 1}), device="cpu")
    eager.solver.use_graph = False
    for _ in range(5):
        eager.step_frame()
    np.testing.assert_array_equal(sim.positions(), eager.positions())
