"""The divergence guard catches a divergence that sets in late (issue 9) and stays silent on
healthy runs.

Late: spot (E = 1e5, ν = 0.3, standard-test step) with ρ = 0.99978, a little above what a long budget
tolerates (the automatic ρ for 1536 iterations is 0.99907), converges to its best check at
iteration 320 (float64) and then climbs by orders of magnitude, long before its objective reaches
the lost-progress threshold; in float32 the climb sets in later and is a matter of rounding.
Healthy: the automatic ρ on spot and a box, a paper shell at 1024 iterations per step, a block
resting on the ground with friction."""

import numpy as np
import pytest
from conftest import box_tets

import frepd
from frepd.bench.convergence import DT, normalize, stretch_and_twist
from frepd.physics.surface_contact import ContactSettings
from frepd.scene import SceneSim, load_scene

pytestmark = pytest.mark.slow  # long steps: hundreds to thousands of iterations each

LATE_RHO = 0.99978
LATE_ITERATIONS = 768
PAST_ITERATIONS = 384  # past the best (320 in float64), before the objective passes the start's


def solid(rest, tets, material, precision):
    builder = frepd.ModelBuilder(gravity=(0, 0, 0))
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest, tets, material)
    return builder.finalize("cpu", precision)


def spot_model(spot_tets, precision, material=None):
    material = material or frepd.Material(youngs_modulus=1e5, poisson_ratio=0.3, density=1000)
    return solid(normalize(spot_tets[0]), spot_tets[1], material, precision)


@pytest.fixture(scope="module")
def spot_reference(spot_tets):
    """The standard test's start and the objective ε* of its converged float64 direct step."""
    model = spot_model(spot_tets, "float64")
    deformed = stretch_and_twist(normalize(spot_tets[0]))
    stats = frepd.PDSolver(model, "direct", iterations=400, tolerance=1e-9, max_iterations=3000).step(
        model.state(deformed), model.state(), None, DT)
    assert stats.converged
    return deformed, stats.objective


def run(model, deformed, **options):
    out = model.state()
    stats = frepd.PDSolver(model, "chebyshev", history=True, **options).step(model.state(deformed), out, None, DT)
    return stats, out


@pytest.mark.parametrize(("precision", "check_every"), [("float32", 8), ("float64", 8), ("float32", 1)])
def test_guard_catches_a_late_divergence(spot_tets, spot_reference, precision, check_every):
    deformed, e_star = spot_reference
    model = spot_model(spot_tets, precision)
    options = dict(iterations=LATE_ITERATIONS, rho=LATE_RHO, check_every=check_every)
    off, _ = run(model, deformed, guard=False, **options)
    on, _ = run(model, deformed, guard=True, **options)
    e = np.asarray(off.energy)

    def gap(x):
        return (x - e_star) / (e[0] - e_star)

    # guard off, it diverged late: the best check is hundreds of iterations in, the last one far
    # above it (measured: gap 0.13 / 2.3 / 0.13 at the end, 1.2e-5 / 6.6e-5 / 1.2e-5 at the best)
    assert check_every * int(np.argmin(e)) >= 256
    assert gap(e[-1]) > 5 * gap(e.min())
    # guard on: it restarted with a smaller ρ late, at most 64 iterations after the best check (the
    # histories agree up to the restarting check; measured 360 / 336 / 355: in float32 on the rise
    # that starts the divergence, before a last dip to the unguarded best at 472), and ended at
    # the best objective it saw, far below the unguarded step's best (measured gap 1.6e-7 /
    # 1.7e-7 / 1.7e-7 against 1.2e-5 / 6.6e-5 / 1.2e-5)
    assert on.restarts >= 1 and on.rho < LATE_RHO and not on.failed
    restart = check_every * (int(np.flatnonzero(np.asarray(on.energy) != e)[0]) - 1)
    assert 256 <= restart <= check_every * int(np.argmin(e)) + 64
    assert on.objective - min(on.energy) <= 1e-7 * (e[0] - e_star)
    assert 0 <= gap(on.objective) < 1e-5 and gap(on.objective) < 0.2 * gap(off.objective)


def test_a_step_that_ran_past_its_best_ends_on_it(spot_tets, spot_reference):
    """Guard off, float64, 384 iterations: the last iterate's objective is above the best (by far
    more than the slack) yet below the start; the step returns the best iterate, the very state a
    step of as many iterations as the best one had returns. (By 512 iterations it climbs past its
    start; float32 turns later, its rounding setting where, and stays near its best to 2048.)"""
    deformed, _ = spot_reference
    model = spot_model(spot_tets, "float64")
    stats, out = run(model, deformed, iterations=PAST_ITERATIONS, rho=LATE_RHO, guard=False)
    e = np.asarray(stats.energy)
    best = 8 * int(np.argmin(e))
    assert e.min() * 1.01 < e[-1] < e[0]  # measured: 136.4 J best (iteration 320), 144.6 J last, 1887 J start
    assert "above the best" in stats.reason and not stats.converged and not stats.failed
    assert stats.objective == e.min()
    _, out_best = run(model, deformed, iterations=best, rho=LATE_RHO, guard=False)
    assert np.array_equal(out.positions(), out_best.positions())
    assert np.array_equal(out.velocities(), out_best.velocities())


def assert_guard_silent(steps):
    """``steps(guard)`` -> (per-step restart counts, final positions): no restart, bitwise equal."""
    restarts_on, q_on = steps(True)
    restarts_off, q_off = steps(False)
    assert max(restarts_on) == 0 and max(restarts_off) == 0
    assert np.array_equal(q_on, q_off)


@pytest.mark.parametrize(("mesh", "material", "precision", "iterations", "check_every"), [
    ("spot", frepd.Material(stiffness=1e5, density=1000), "float32", 768, 8),
    ("spot", frepd.Material(stiffness=1e6, density=1000), "float32", 1024, 1),  # Chebyshev's ripple
    ("box", frepd.Material(youngs_modulus=1e6, poisson_ratio=0.3, density=1000), "float32", 1536, 8),
    ("box", frepd.Material(youngs_modulus=1e6, poisson_ratio=0.3, density=1000), "float64", 1536, 8),
])
def test_guard_is_silent_at_the_automatic_rho(spot_tets, mesh, material, precision, iterations, check_every):
    rest, tets = (normalize(spot_tets[0]), spot_tets[1]) if mesh == "spot" else box_tets(6)
    model = solid(rest, tets, material, precision)
    deformed = stretch_and_twist(rest)

    def steps(guard):
        stats, out = run(model, deformed, iterations=iterations, check_every=check_every, guard=guard)
        assert stats.converged
        return [stats.restarts], out.positions()

    assert_guard_silent(steps)


def test_guard_is_silent_on_a_shell_at_many_iterations():
    """Paper test 1 (membrane + bending, pinned edge, lifted by a handle) at 1024 iterations per
    step: once converged, float32 ε creeps up by up to 8e-5 of itself, below the late-rise floor."""

    def steps(guard):
        sim = SceneSim(load_scene("paper-test-1", {"solver.iterations": 1024}), device="cpu")
        sim.solver.guard = guard
        restarts = [s.restarts for _ in range(3) for s in sim.step_frame()]
        return restarts, sim.positions()

    assert_guard_silent(steps)


def test_guard_is_silent_on_a_block_resting_with_friction():
    """A soft block at rest on the ground (μ = 0.5) under gravity tilted by 10° (it sticks): contact
    and friction make the objective wander near the solution, which is no divergence."""
    theta = np.radians(10.0)
    rest, tets = box_tets(3, size=(0.2, 0.2, 0.2))
    rest = rest + [0.0, 0.1, 0.0]
    builder = frepd.ModelBuilder(gravity=(9.81 * np.sin(theta), -9.81 * np.cos(theta), 0.0))
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest, tets, frepd.Material(youngs_modulus=1e5, poisson_ratio=0.3, density=1000))
    builder.add_ground(0.0, friction=0.5)
    model = builder.finalize("cpu", "float32")

    def steps(guard):
        solver = frepd.PDSolver(model, "chebyshev", iterations=256, guard=guard)
        a, b = model.state(), model.state()
        restarts = []
        for _ in range(20):
            stats = solver.step(a, b, None, 1 / 60)
            assert not stats.failed, stats.reason
            restarts.append(stats.restarts)
            a, b = b, a
        q = a.positions()
        assert q[:, 1].min() > -1e-4 and abs(q[:, 0].mean() - rest[:, 0].mean()) < 5e-3  # on the ground, stuck
        return restarts, q

    assert_guard_silent(steps)
