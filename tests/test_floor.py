"""The rounding floor: a step whose gradient stops falling above its tolerance says so in its
StepStats."""

import numpy as np
import pytest
from conftest import box_tets

import frepd
from frepd.physics.surface_contact import ContactSettings

LIMIT = 512


def resting_block(precision: str, youngs_modulus: float = 1e8):
    """A stiff block resting on the ground at its rest shape (0.2 × 0.1 × 0.2 m, 1000 kg/m³)."""
    rest, tets = box_tets(3, size=(0.2, 0.1, 0.2))
    rest[:, 1] -= rest[:, 1].min()
    builder = frepd.ModelBuilder()
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest, tets, frepd.Material(youngs_modulus=youngs_modulus, poisson_ratio=0.3, density=1000))
    builder.add_ground(0.0)
    return builder.finalize("cpu", precision)


def settle(model, steps: int = 6, **settings) -> list:
    solver = frepd.PDSolver(model, "chebyshev", **settings)
    a, b = model.state(), model.state()
    stats = []
    for _ in range(steps):
        stats.append(solver.step(a, b, None, 1 / 60))
        a, b = b, a
    return stats


# below the float32 floor of this block (its gradient stays at 2.3e-7 of its scale, measured: the
# rounding of the stored per-element forces, docs/design.md, "Precision"), within float64's reach
TOLERANCE = 1e-8


def test_float32_stops_at_its_floor_and_says_so():
    stats = settle(resting_block("float32"), tolerance=TOLERANCE, max_iterations=LIMIT)
    last = stats[-1]
    assert not last.converged and not last.failed
    assert last.reason is not None and "rounding floor of float32" in last.reason
    # the ratio the reason names is above the tolerance: the floor is real, not a mislabel
    stayed = float(last.reason.split("stayed at ")[1].split(" ")[0])
    assert stayed > TOLERANCE


def test_float64_reaches_the_same_tolerance():
    # the same case in float64 converges: the float32 floor above is rounding, not the iteration
    stats = settle(resting_block("float64"), tolerance=TOLERANCE, max_iterations=LIMIT)
    assert all(s.converged and s.reason is None for s in stats[1:])


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_fixed_iterations_report_the_floor_without_stopping(precision):
    stats = settle(resting_block(precision), steps=3, iterations=200)
    assert all(s.iterations == 200 for s in stats)
    floor = [s for s in stats if s.reason and "rounding floor" in s.reason]
    assert all(not s.converged and not s.failed for s in floor)
    assert np.all([s.converged or s in floor for s in stats])
