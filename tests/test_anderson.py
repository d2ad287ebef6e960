"""Anderson acceleration of the local/global loop (PDSolver(..., anderson=m)), float64, small box:
never a higher objective than the plain iteration, the same fixed point as a converged direct
solve, the energy-decrease safeguard, and anderson=0 exactly the plain solver."""

import numpy as np
import pytest
from conftest import box_tets

from frepd.bench.convergence import normalize, stretch_and_twist
from frepd.errors import FrepdInputError
from frepd.physics.builder import ModelBuilder
from frepd.physics.materials import Material
from frepd.physics.surface_contact import ContactSettings
from frepd.solvers.pd import PDSolver

DT = 1.0 / 30.0
METHODS = ("direct", "chebyshev", "jacobi", "cg", "direct+chebyshev")


@pytest.fixture(scope="module")
def case():
    """A 2:1 box of 162 tets (E = 1e5 Pa, ν = 0.3), its stretched-and-twisted start and the
    fixed point of its step from a converged float64 direct solve."""
    rest, tets = box_tets(3, (1.0, 2.0, 1.0))
    rest = normalize(rest)
    builder = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest, tets, Material(youngs_modulus=1e5, poisson_ratio=0.3, density=1000.0))
    model = builder.finalize(device="cpu", precision="float64")
    start = stretch_and_twist(rest)
    out = model.state()
    PDSolver(model, "direct", iterations=2000).step(model.state(start), out, None, DT)
    return model, start, out.positions()


def _step(model, start, method, iterations, anderson, **kwargs):
    solver = PDSolver(model, method, iterations=iterations, anderson=anderson, **kwargs)
    out = model.state()
    stats = solver.step(model.state(start), out, None, DT)
    return solver, stats, out.positions()


def _error(x, x_star, x0):
    return np.linalg.norm(x - x_star) / np.linalg.norm(x0 - x_star)


@pytest.mark.parametrize("method", METHODS)
def test_never_above_the_plain_iteration(case, method):
    model, start, _ = case
    rho, gamma = PDSolver(model, method, iterations=64).parameters(DT)
    for iterations in (3, 12, 40):
        plain = _step(model, start, method, iterations, 0, rho=rho, gamma=gamma)[1]
        accelerated = _step(model, start, method, iterations, 5, rho=rho, gamma=gamma)[1]
        assert accelerated.objective <= plain.objective * (1 + 1e-12), (method, iterations)
        assert not accelerated.failed


@pytest.mark.parametrize("method", METHODS)
def test_reaches_the_fixed_point_of_a_direct_solve(case, method):
    model, start, x_star = case
    solver, stats, x = _step(model, start, method, 300, 5)
    counts = solver.anderson.counts()
    assert counts["accepted"] > 0
    assert _error(x, x_star, start) < 1e-7, method
    # the plain iteration is still far from it after as many iterations as the direct AA needs
    if method == "direct":
        few = 16
        plain = _error(_step(model, start, method, few, 0)[2], x_star, start)
        fast = _error(_step(model, start, method, few, 5)[2], x_star, start)
        assert fast < 0.05 * plain


def test_safeguard_fires_and_recovers(case):
    """On a strong stretch and twist the accelerated iterate of the direct step's 6th iteration
    has a higher objective than the 5th (0.4 % above the minimum, far from rounding): the
    safeguard replaces it by the plain iterate and restarts the history; the objective keeps
    falling at every iteration after it (up to the 16th: further on, within 1e-8 of the minimum,
    the plain iteration itself raises this objective a little — the volume projection of the
    strongly squashed tets is not the exact closest point) and the step reaches the direct
    solve's fixed point, closer than the plain iteration."""
    model = case[0]
    start = stretch_and_twist(model.rest_positions, 2.0, 3.0)
    out = model.state()
    PDSolver(model, "direct", iterations=2000).step(model.state(start), out, None, DT)
    x_star = out.positions()
    first = _step(model, start, "direct", 5, 5)[0].anderson.counts()
    sixth = _step(model, start, "direct", 6, 5)[0].anderson.counts()
    assert first == {"accepted": 4, "rejected": 0} and sixth["rejected"] == 1
    solver, stats, x = _step(model, start, "direct", 60, 5, check_every=1, history=True)
    energy = np.asarray(stats.energy)
    assert np.all(np.diff(energy[:17]) < 0), energy
    assert solver.anderson.counts()["accepted"] > sixth["accepted"]
    plain = _step(model, start, "direct", 60, 0)[2]
    assert _error(x, x_star, start) < min(1e-5, _error(plain, x_star, start))


@pytest.mark.parametrize("method", ("direct", "chebyshev", "jacobi"))
def test_zero_window_is_the_plain_solver(case, method):
    model, start, _ = case
    plain, _, x_plain = _step(model, start, method, 24, 0, rho=0.5, gamma=0.9)
    default = PDSolver(model, method, iterations=24, rho=0.5, gamma=0.9)
    out = model.state()
    default.step(model.state(start), out, None, DT)
    assert plain.anderson is None
    assert not any(key.startswith("anderson") for key in plain.launches._commands)
    np.testing.assert_array_equal(x_plain, out.positions())


def test_bad_window_is_refused(case):
    model = case[0]
    with pytest.raises(FrepdInputError, match="anderson"):
        PDSolver(model, "direct", anderson=-1)


@pytest.mark.parametrize("method", ("direct", "chebyshev"))
def test_resting_on_the_ground(method):
    """A box settling on the ground (held vertices, friction): AA keeps the contact path as it is
    (no vertex below the ground, no failed step) and ends where a plain solver with ten times the
    iterations ends, at an objective no higher than the plain one with the same iterations."""
    rest, tets = box_tets(3, (0.4, 0.4, 0.4))
    builder = ModelBuilder(gravity=(0.0, -9.81, 0.0))
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest + np.array([0.0, 0.21, 0.0]), tets,
                      Material(youngs_modulus=1e5, poisson_ratio=0.3, density=1000.0))
    builder.add_ground(height=0.0)
    model = builder.finalize(device="cpu", precision="float64")

    def settle(iterations, anderson):
        solver = PDSolver(model, method, iterations=iterations, anderson=anderson)
        state, other = model.state(), model.state()
        for _ in range(20):
            stats = solver.step(state, other, None, 1.0 / 60.0)
            assert not stats.failed, stats.reason
            state, other = other, state
        return state.positions(), stats.objective

    x, objective = settle(30, 5)
    x_plain, objective_plain = settle(30, 0)
    x_converged = settle(300, 0)[0]
    assert x[:, 1].min() >= 0.0
    assert objective <= objective_plain * (1 + 1e-9)
    assert np.abs(x - x_converged).max() < 1e-5


@pytest.mark.parametrize("method", ("direct", "jacobi"))
def test_tolerance_stop_comes_sooner(case, method):
    """With a tolerance the loop runs check_every = 3 iterations per round (an odd count: the
    iterate buffers swap back after each round): AA stops sooner, as close to the fixed point.
    (On this 162-tet box Chebyshev is as fast as AA; the spot test below is where AA wins.)"""
    model, start, x_star = case
    options = {"tolerance": 1e-6, "max_iterations": 3000, "check_every": 3}
    _, plain, x_plain = _step(model, start, method, 16, 0, **options)
    _, fast, x = _step(model, start, method, 16, 5, **options)
    assert plain.converged and fast.converged
    assert fast.iterations < 0.7 * plain.iterations
    assert _error(x, x_star, start) < 2 * _error(x_plain, x_star, start)


@pytest.mark.slow
def test_chebyshev_step_three_times_fewer_iterations_on_spot(spot_tets):
    """Issue 9's goal on the bundled spot (9621 tets, E = 1e5 Pa, ν = 0.3, float64, the
    stretched-and-twisted step of bench peers): AA(5) in place of the Chebyshev weights, after
    512 iterations, is closer to the fixed point of a converged direct solve than plain
    Chebyshev after 3 × 512 (measured 4e-4 against 2e-3), and the safeguard accepts most of
    its iterates."""
    vertices, tets = spot_tets
    rest = normalize(vertices)
    builder = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest, tets, Material(youngs_modulus=1e5, poisson_ratio=0.3, density=1000.0))
    model = builder.finalize(device="cpu", precision="float64")
    start = stretch_and_twist(rest)
    solver, stats, x_star = _step(model, start, "direct", 400, 0, tolerance=1e-9, max_iterations=3000)
    assert stats.converged
    rho, gamma = PDSolver(model, "chebyshev", iterations=1024).parameters(DT)
    plain = _error(_step(model, start, "chebyshev", 3 * 512, 0, rho=rho, gamma=gamma)[2], x_star, start)
    solver, _, x = _step(model, start, "chebyshev", 512, 5, rho=rho, gamma=gamma)
    fast = _error(x, x_star, start)
    assert fast < min(plain, 1e-3), (fast, plain)
    counts = solver.anderson.counts()
    assert counts["accepted"] > counts["rejected"], counts


@pytest.mark.parametrize(("method", "gamma"), [("chebyshev", None), ("direct+chebyshev", 1.0)])
def test_anderson_in_place_of_chebyshev_tunes_no_rho(case, method, gamma):
    """AA takes the place of the Chebyshev weights, so its solver tunes only γ (the plain Jacobi
    one of the spectrum; 1 for the direct step) and reports ρ = 0, with no probe runs."""
    model = case[0]
    tuning = PDSolver(model, method, iterations=64, anderson=5).tuning(DT)
    assert tuning.rho == 0.0 and tuning.rule == "fixed" and not tuning.candidates
    plain_gamma = PDSolver(model, "jacobi", iterations=64).parameters(DT)[1]
    assert tuning.gamma == (plain_gamma if gamma is None else gamma)
