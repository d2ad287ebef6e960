"""The viewer's control panel: one function per folder (statistics, simulation, solver, surface,
grabbing). Every control that changes the simulation queues its change on the simulation thread
(``viewer.loop.call``) and reports a failure in the statistics overlay."""

from __future__ import annotations

import dataclasses

from frepd.solvers.pd import METHODS, PDSolver

ELASTIC_KINDS = ("strain", "volume", "membrane", "bending")  # what the stiffness control scales
MAX_LEVEL = 16


def switch_method(sim, method: str) -> None:
    """Give ``sim`` (a SceneSim) a solver with the global step ``method`` and every other setting
    of its current solver (what the "Global step" control does, on the simulation thread)."""
    sim.solver = PDSolver(sim.model, dataclasses.replace(sim.solver.options, method=method))


def apply_parameters(sim, auto: bool, rho: float, gamma: float) -> None:
    """On the simulation thread: ``auto`` makes SceneSim tune (ρ, γ) once more at the next frame
    and keep them; otherwise ``rho`` and ``gamma`` are used as they are."""
    if auto:
        sim.parameters = None
        sim.solver.set_parameters(rho="auto", gamma="auto")
    else:
        sim.set_parameters(rho, gamma)


def build_controls(viewer) -> dict:
    """Build the panel of ``viewer`` (a frepd.viewer.Viewer); returns its controls by name, for
    scripts and tests (assigning a control's ``.value`` runs it)."""
    gui = viewer.server.gui
    with gui.add_folder("Statistics"):
        viewer._overlay = gui.add_markdown("starting…")
    return {**_simulation_controls(viewer), **_solver_controls(viewer), **_surface_controls(viewer),
            **_grabbing_controls(viewer)}


def _simulation_controls(viewer) -> dict:
    gui, loop, sim = viewer.server.gui, viewer.loop, viewer.sim
    with gui.add_folder("Simulation"):
        pause = gui.add_button("Pause")
        step = gui.add_button("Step one frame")
        reset = gui.add_button("Reset")
        realtime = gui.add_checkbox("Real time", initial_value=loop.realtime,
                                    hint="Pace frames to simulated time; off: as fast as it runs.")
    viewer._pause_button = pause

    @pause.on_click
    def _(_event) -> None:
        loop.set_paused(not loop.paused)
        pause.label = "Resume" if loop.paused else "Pause"

    step.on_click(lambda _event: loop.step_once())

    def reset_simulation() -> None:
        sim.reset()
        loop.publish()

    @reset.on_click
    def _(_event) -> None:
        viewer.release_all()
        viewer._report(loop.call(reset_simulation))

    @realtime.on_update
    def _(_event) -> None:
        loop.realtime = realtime.value

    return {"pause": pause, "step": step, "reset": reset, "realtime": realtime}


def _solver_controls(viewer) -> dict:
    gui, loop, sim = viewer.server.gui, viewer.loop, viewer.sim
    with gui.add_folder("Solver"):
        method = gui.add_dropdown("Global step", METHODS, initial_value=sim.solver.method)
        iterations = gui.add_slider("Iterations per step", min=1, max=256, step=1,
                                    initial_value=int(sim.solver.iterations))
        stiffness = gui.add_slider("Stiffness ×", min=0.1, max=10.0, step=0.1, initial_value=1.0,
                                   hint="Scales the elastic constraint weights of every object.")
        auto = gui.add_checkbox("Auto ρ/γ", initial_value=True)
        rho = gui.add_slider("ρ", min=0.5, max=0.9999, step=0.0001, initial_value=0.99, disabled=True)
        gamma = gui.add_slider("γ", min=0.1, max=1.9, step=0.01, initial_value=0.9, disabled=True)
    base_weights = {k: sim.model.group(k).weights.copy() for k in ELASTIC_KINDS if sim.model.group(k)}

    def parameters() -> None:
        apply_parameters(sim, auto.value, float(rho.value), float(gamma.value))

    def switch() -> None:
        switch_method(sim, method.value)
        parameters()

    def scale(factor: float) -> None:
        for kind, base in base_weights.items():
            sim.model.set_weights(kind, base * factor)

    method.on_update(lambda _event: viewer._report(loop.call(switch)))
    iterations.on_update(lambda _event: viewer._report(loop.call(
        lambda: sim.solver.set_iterations(int(iterations.value)))))

    @stiffness.on_update
    def _(_event) -> None:
        factor = float(stiffness.value)
        viewer._report(loop.call(lambda: scale(factor)))

    def set_parameters(_event) -> None:
        rho.disabled = gamma.disabled = auto.value
        viewer._report(loop.call(parameters))

    @auto.on_update
    def _(event) -> None:
        frame = loop.frames.get()[1]
        if not auto.value and frame is not None and frame.stats:  # start manual from the tuned values
            rho.value = round(float(frame.stats[-1].rho), 4)
            gamma.value = round(float(frame.stats[-1].gamma), 2)
        set_parameters(event)

    rho.on_update(lambda event: None if auto.value else set_parameters(event))
    gamma.on_update(lambda event: None if auto.value else set_parameters(event))
    return {"method": method, "iterations": iterations, "stiffness": stiffness, "auto": auto, "rho": rho,
            "gamma": gamma}


def _surface_controls(viewer) -> dict:
    gui = viewer.server.gui
    with gui.add_folder("Surface"):
        level = gui.add_slider("Tessellation level", min=1, max=MAX_LEVEL, step=1, initial_value=viewer.mesher.level,
                               hint="L² triangles per patch; normals from the exact field.")
        display = gui.add_slider("Display updates / s", min=1, max=60, step=1, initial_value=viewer.display_hz,
                                 hint="Lower it when the browser falls behind (software WebGL).")
    level.on_update(lambda _event: viewer.mesher.set_level(int(level.value)))

    @display.on_update
    def _(_event) -> None:
        viewer.display_hz = float(display.value)

    return {"level": level, "display": display}


def _grabbing_controls(viewer) -> dict:
    gui = viewer.server.gui
    with gui.add_folder("Grabbing"):
        gui.add_markdown("Click the surface: a grab with a gizmo. Drag the surface: a pull until you let go.")
        viewer._gui_grab_stiffness = gui.add_number("Grab stiffness (N/m)", initial_value=0.0, min=0.0,
                                                    hint="0: the scene's default.")
        release_all = gui.add_button("Release all grabs")
        viewer._grab_folder = gui.add_folder("Grabs")
    release_all.on_click(lambda _event: viewer.release_all())
    return {"grab_stiffness": viewer._gui_grab_stiffness, "release_all": release_all}
