"""``frepd bench frames``: the paper's per-frame table for its tests 1–3 (docs/design.md, "Reference numbers").

Each bundled object ``paper_test{1,2,3}.frep`` is a flat shell (y = 0) pinned along its edge
of lowest x and hanging under gravity: Young's modulus 100 kPa, Poisson ratio 0.3, 1 cm thick,
1000 kg/m³; one implicit-Euler step of h = 1/60 s per frame with 64 Chebyshev iterations
(automatic ρ/γ), then the surface is tessellated at level 8 and ray cast exactly at 640×480.
Every column is the median over ``frames`` frames after ``warmup`` frames, in wall-clock time
and (CPU device) in process CPU time, which leaves out waiting for a core on a shared machine;
kernel compilation (the first frame) and the automatic ρ/γ are timed apart.
"""

from __future__ import annotations

import time
from importlib import resources
from pathlib import Path

import numpy as np

from frepd.bench import machine_description
from frepd.bench.scale import run_context
from frepd.errors import FrepdInputError
from frepd.geometry.field import PatchField
from frepd.geometry.tessellate import Tessellator
from frepd.io.frep_format import load_frep
from frepd.physics.builder import ModelBuilder
from frepd.physics.materials import Material
from frepd.physics.surface_contact import ContactSettings
from frepd.render.camera import Camera
from frepd.render.renderer import PatchRenderer
from frepd.solvers.pd import PDSolver

TESTS = (1, 2, 3)
DT = 1.0 / 60.0
ITERATIONS = 64
LEVEL = 8
WIDTH, HEIGHT = 640, 480
MATERIAL = Material(youngs_modulus=1e5, poisson_ratio=0.3, density=1000.0, thickness=0.01)


def paper_test_path(test: int) -> Path:
    """The bundled .frep file of the paper's test ``test`` (1, 2 or 3)."""
    if test not in TESTS:
        raise FrepdInputError(f"paper test {test} does not exist; choose from {', '.join(map(str, TESTS))}")
    return Path(str(resources.files("frepd") / "data" / f"paper_test{test}.frep"))


def pinned_edge(vertices: np.ndarray) -> np.ndarray:
    """Indices of the vertices on the edge of lowest x (within 1e-9 of the object's size)."""
    x = vertices[:, 0]
    return np.flatnonzero(x <= x.min() + 1e-9 * float(np.ptp(vertices, axis=0).max()))


def run_test(test: int, device: str, precision: str, frames: int, warmup: int) -> dict:
    """The table row of one paper test; times in ms."""
    obj, _, _ = load_frep(paper_test_path(test))
    t0 = time.perf_counter()
    builder = ModelBuilder(gravity=(0.0, -9.81, 0.0))
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    obj.add_to(builder, MATERIAL)
    builder.pin(pinned_edge(obj.vertices))
    model = builder.finalize(device=device, precision=precision)
    solver = PDSolver(model, "chebyshev", iterations=ITERATIONS)
    field = PatchField(obj, device, precision)
    tessellator = Tessellator(field, LEVEL)
    renderer = PatchRenderer([field])
    lo, hi = obj.vertices.min(axis=0), obj.vertices.max(axis=0)
    size = float((hi - lo).max())
    # the sheet swings down about its pinned edge: frame the box it sweeps
    camera = Camera.framing(lo - np.array([0.0, size, 0.0]), hi + np.array([0.0, 0.1 * size, 0.0]),
                            direction=(0.6, 0.5, 1.0))
    setup_ms = 1e3 * (time.perf_counter() - t0)
    t0 = time.perf_counter()
    solver.parameters(DT)
    tuning_ms = 1e3 * (time.perf_counter() - t0)
    state, spare, control = model.state(), model.state(), model.control()
    parts = ("simulation", "tessellation", "render")
    times = {f"{p}_{clock}": [] for p in parts for clock in ("ms", "cpu_ms")}
    first_frame_ms = None
    for frame in range(warmup + frames):
        marks = [(time.perf_counter(), time.process_time())]
        stats = solver.step(state, spare, control, DT)
        state, spare = spare, state
        marks.append((time.perf_counter(), time.process_time()))
        field.update_frames(state.positions())  # the object's vertex order (the model's may differ)
        tessellator.run()
        tessellator.positions.numpy()  # waits for the device
        marks.append((time.perf_counter(), time.process_time()))
        image, _ = renderer.render(WIDTH, HEIGHT, camera)
        marks.append((time.perf_counter(), time.process_time()))
        if frame == 0:
            first_frame_ms = 1e3 * (marks[-1][0] - marks[0][0])
        if frame >= warmup:
            for p, (a, b) in zip(parts, zip(marks[:-1], marks[1:], strict=True), strict=True):
                times[f"{p}_ms"].append(1e3 * (b[0] - a[0]))
                times[f"{p}_cpu_ms"].append(1e3 * (b[1] - a[1]))
    q = state.positions()
    # the tessellated surface follows the simulated particles: the largest distance (m) between
    # a patch's sample centroid and its base triangle's centroid (the frames were once fed the
    # model's internal vertex order, a scrambled surface of the same extent)
    samples = tessellator.positions.numpy().astype(np.float64)
    patch_of = tessellator.sample_patch.numpy()
    centroids = np.stack([np.bincount(patch_of, samples[:, k]) for k in range(3)], 1)
    centroids /= np.bincount(patch_of)[:, None]
    patch_gap = float(np.linalg.norm(centroids - q[obj.triangles].mean(axis=1), axis=1).max())
    median = {k: float(np.median(v)) for k, v in times.items()}
    if model.device.is_cuda:  # host CPU time says nothing about GPU work
        median = {k: (None if "cpu" in k else v) for k, v in median.items()}
    total = sum(median[f"{p}_ms"] for p in parts)
    cpu_total = None if model.device.is_cuda else sum(median[f"{p}_cpu_ms"] for p in parts)
    return {
        "test": test, "object": f"paper_test{test}.frep", "patches": obj.patch_count,
        "perturbations": obj.perturbation_count, "iterations": ITERATIONS, "particles": int(model.particle_count),
        "pinned": int(model.pinned_mask.sum()), "constraints": int(model.constraint_count),
        "constraint_kinds": {g.kind: int(g.count) for g in model.groups},
        **median, "total_ms": total, "fps": 1e3 / total, "simulation_fps": 1e3 / median["simulation_ms"],
        "total_cpu_ms": cpu_total, "cpu_fps": None if cpu_total is None else 1e3 / cpu_total,
        "setup_ms": setup_ms, "tuning_ms": tuning_ms, "first_frame_ms": first_frame_ms,
        "rho": stats.rho, "gamma": stats.gamma,
        "lowest_point_m": float(q[:, 1].min()), "finite": bool(np.all(np.isfinite(q))),
        "surface_patch_gap_m": patch_gap, "size_m": size,
        "image_mean": float(np.asarray(image, dtype=np.float64).mean()),
    }


def run_frames(tests=TESTS, device: str = "cpu", precision: str = "float32", frames: int = 10,
               warmup: int = 4, progress=None) -> dict:
    """The table for ``tests``: one row per test (see :func:`run_test`). Returns the JSON document."""
    import warp as wp

    if frames < 1 or warmup < 1:
        raise FrepdInputError("--frames and --warmup must be at least 1 (the first frame compiles the kernels)")
    for t in tests:
        paper_test_path(t)
    rows = []
    for t in tests:
        if progress:
            progress(f"paper test {t}")
        rows.append(run_test(t, device, precision, frames, warmup))
    return {"benchmark": "frames", "device": str(wp.get_device(device)), "precision": precision,
            "machine": machine_description(), **run_context(), "dt": DT, "iterations": ITERATIONS,
            "tessellation_level": LEVEL, "image": [WIDTH, HEIGHT], "frames": frames, "warmup": warmup,
            "material": {"youngs_modulus": MATERIAL.youngs_modulus, "poisson_ratio": MATERIAL.poisson_ratio,
                         "density": MATERIAL.density, "thickness": MATERIAL.thickness},
            "rows": rows}
