"""The cost of one local/global iteration (the speed benchmark): CPU or device time per
iteration and per tet-iteration of the default Chebyshev step, with the convergence check every 8
iterations or every one, and the affine coarse correction on or off, measured side by side."""

from __future__ import annotations

import itertools
import os
import time
from pathlib import Path

import numpy as np
import warp as wp

from frepd.bench import machine_description
from frepd.physics.surface_contact import ContactSettings
from frepd.precision import init_warp

CHECK_EVERY = (8, 1)
COARSE = (True, False)
STIFFNESS = 1e5  # Pa, the standard convergence test's middle stiffness
DT = 1 / 30  # s


def run_iteration_bench(mesh: str | Path, iterations: int = 64, repeats: int = 5, device: str = "cpu",
                        precision: str = "float32", mesher: str = "tetgen") -> dict:
    """Time one step of ``iterations`` Chebyshev iterations (ρ = 0.99, γ = 0.6 fixed, so no tuning
    is timed) on ``mesh`` (a tet mesh, or a closed surface tetrahedralized by ``mesher``), strain
    constraints of stiffness STIFFNESS, no gravity or contact, from a stretched start, for every
    (check_every, coarse) pair. The pairs take turns over ``repeats`` rounds (so a busy machine
    slows them alike); each reports its fastest and median round as ms per iteration and µs per
    tet-iteration, from process CPU time on the CPU (the time it ran, not waited for a core) and
    wall time on a GPU. Returns the JSON document."""
    import frepd
    from frepd.io.meshes import load_solid

    init_warp()
    vertices, tets = load_solid(mesh, mesher=mesher)
    dev = wp.get_device(device)
    clock = time.perf_counter if dev.is_cuda else time.process_time
    runs = {}
    for check_every, coarse in itertools.product(CHECK_EVERY, COARSE):
        builder = frepd.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
        builder.add_solid(vertices, tets, frepd.Material(stiffness=STIFFNESS, density=1000.0))
        model = builder.finalize(device, precision)
        solver = frepd.PDSolver(model, "chebyshev", iterations=iterations, check_every=check_every, rho=0.99,
                                gamma=0.6, coarse=coarse)
        start, out = model.state(vertices * np.array([1.1, 0.9, 1.0])), model.state()
        solver.step(start, out, None, DT)  # compiles the kernels, records the launches
        solver.step(start, out, None, DT)  # captures the graph the timed steps replay
        runs[(check_every, coarse)] = (solver, start, out, [], [])
    for _ in range(repeats):
        for solver, start, out, times, used in runs.values():
            t0 = clock()
            stats = solver.step(start, out, None, DT)
            wp.synchronize_device(dev)
            times.append(clock() - t0)
            used.append(stats.iterations)
    rows = []
    for (check_every, coarse), (_, _, _, times, used) in runs.items():
        best, median = min(times), float(np.median(times))
        rows.append({"check_every": check_every, "coarse": coarse, "repeats": repeats, "iterations_used": used,
                     "ms_per_iteration": 1e3 * best / iterations, "median_ms_per_iteration": 1e3 * median / iterations,
                     "us_per_tet_iteration": 1e6 * best / iterations / len(tets),
                     "median_us_per_tet_iteration": 1e6 * median / iterations / len(tets)})
    return {"mesh": str(mesh), "tets": int(len(tets)), "vertices": int(len(vertices)), "iterations": iterations,
            "device": str(dev), "precision": precision, "clock": "wall" if dev.is_cuda else "process CPU",
            "machine": machine_description(), "load_average": os.getloadavg()[0], "frepd": frepd.__version__,
            "warp": wp.__version__, "rows": rows}
