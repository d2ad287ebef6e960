"""Rounding that follows the object, not the coordinates (docs/design.md, "Precision"): a resting
block's iterations per step, translation invariance, and float32 against float64 on every
bundled scene."""

import numpy as np
import pytest

import frepd
from frepd.scene import SceneSim, bundled_scenes, load_scene
from frepd.scene.objects import box_grid
from frepd.solvers.pd import PDSolver

DT = 1 / 60


def resting_block(precision: str, shift=(0.0, 0.0, 0.0)):
    """The soft block (0.2 × 0.1 × 0.2 m, E = 1 MPa, ν = 0.3, 1000 kg/m³) standing on the ground,
    block and ground moved by ``shift`` (m)."""
    rest, tets = box_grid((4, 2, 4), (0.2, 0.1, 0.2))
    shift = np.asarray(shift, dtype=np.float64)
    builder = frepd.ModelBuilder()
    builder.add_solid(rest + [0.0, 0.05, 0.0] + shift, tets,
                      frepd.Material(youngs_modulus=1e6, poisson_ratio=0.3, density=1000))
    builder.add_ground(float(shift[1]))
    return builder.finalize("cpu", precision)


def run_steps(model, solver, steps: int):
    a, b = model.state(), model.state()
    stats = []
    for _ in range(steps):
        stats.append(solver.step(a, b, None, DT))
        a, b = b, a
    return a, stats


# iterations per step once at rest (the last 15 of 45 steps), tolerance 1e-3 of the weight: at most
# 8 in float64 and, with the step solving for its move in a float64 local step, in float32 too
# (docs/design.md, "Precision"; the float32 limit asked of it is 16, where it once spent all 256)
METHODS = ("jacobi", "chebyshev", "direct", "direct+chebyshev", "cg")
AT_REST = [(precision, method, 8) for precision in ("float32", "float64") for method in METHODS]


@pytest.mark.parametrize("precision, method, limit", AT_REST)
def test_resting_block_meets_a_1e3_tolerance_in_few_iterations(precision, method, limit):
    model = resting_block(precision)
    solver = PDSolver(model, method, tolerance=1e-3, max_iterations=256)
    _, stats = run_steps(model, solver, 45)
    at_rest = stats[-15:]
    assert all(s.converged for s in at_rest)
    assert max(s.iterations for s in at_rest) <= limit


def test_a_scene_moved_by_1_km_keeps_its_trajectory():
    """The block and its ground 1 km along x (and 1 km up) settle to the origin's shape within
    1e-6 m: the device holds positions relative to the model's origin (float64 on the host)."""
    reference = run_steps(*(lambda m: (m, PDSolver(m)))(resting_block("float32")), 30)[0].positions()
    shift = np.array([1000.0, 1000.0, 0.0])
    model = resting_block("float32", shift)
    assert np.array_equal(model.origin, shift)
    moved = run_steps(model, PDSolver(model), 30)[0].positions() - shift
    assert np.abs(moved - reference).max() < 1e-6
    assert np.abs(reference - resting_block("float32").rest_positions).max() > 1e-5  # it did move


# max |q32 - q64| after FRAMES frames, as a fraction of the scene's bounding-box diagonal: solids
# agree to a few ulp of their size; the draped sheet (a 2-D membrane sliding over a sphere) to less;
# spot-drop stops each step at a 1e-2 gradient tolerance, so the precisions stop at different iterates
# (1.5e-5 of its size after 6 frames); in the stack, contact between the bodies clamps unconverged
# 64-iteration steps, so the precisions stop at different iterates (2.1e-4 of its size after 6 frames)
FRAMES = 6
# contact between objects makes a step a non-smooth map (a bound holds or not, a pair enters the
# margin or not), so the precisions of the contact scenes part by up to ~3e-3 of their size (organ-pair)
CONTACT_TOLERANCE = 6e-3
SCENE_TOLERANCE = {"sheet-drape": 5e-4, "spot-drop": 5e-5, "stack": CONTACT_TOLERANCE, "organ-pair": CONTACT_TOLERANCE,
                   "sheet-fold": CONTACT_TOLERANCE, "bar-fold": CONTACT_TOLERANCE}
SOLID_TOLERANCE = 1e-5


@pytest.mark.parametrize("name", bundled_scenes())
def test_float32_agrees_with_float64_on_the_bundled_scene(name):
    positions = {}
    for precision in ("float32", "float64"):
        sim = SceneSim(load_scene(name, {"simulation.frames": FRAMES, "simulation.precision": precision}), "cpu")
        for _ in range(FRAMES - 1):
            sim.step_frame()
        positions[precision] = sim.positions()
    q = positions["float64"]
    size = np.linalg.norm(q.max(axis=0) - q.min(axis=0))
    assert np.abs(positions["float32"] - q).max() <= SCENE_TOLERANCE.get(name, SOLID_TOLERANCE) * size
