"""Global steps against the direct solver's fixed point (float64), and the Chebyshev speed-up."""

import numpy as np
import pytest
from conftest import box_tets

import frepd
from frepd.bench.convergence import DT, normalize, stretch_and_twist

ITERATIONS = {"jacobi": 3000, "chebyshev": 600, "direct+chebyshev": 200, "cg": 300}


@pytest.fixture(scope="module")
def box_case():
    rest, tets = box_tets(3, size=(1.0, 0.6, 0.4))
    deformed = stretch_and_twist(rest, 1.3, 0.8)
    builder = frepd.ModelBuilder(gravity=(0, 0, 0))
    builder.add_solid(rest, tets, frepd.Material(stiffness=1e4, density=1000))
    model = builder.finalize("cpu", "float64")
    direct = frepd.PDSolver(model, "direct", iterations=400, history=True)
    out = model.state()
    stats = direct.step(model.state(deformed), out, None, DT)
    return model, deformed, stats, out.positions()


def test_direct_objective_decreases_monotonically(box_case):
    _, _, stats, _ = box_case
    e = np.asarray(stats.energy)
    assert np.all(np.diff(e) <= 1e-12 * e[0])
    assert e[-1] < 0.9 * e[0]


@pytest.mark.parametrize("method", list(ITERATIONS))
def test_iterative_steps_reach_direct_fixed_point(box_case, method):
    model, deformed, reference, q_star = box_case
    e_star = reference.energy[-1]
    solver = frepd.PDSolver(model, method, iterations=ITERATIONS[method], cg_iterations=20)
    out = model.state()
    stats = solver.step(model.state(deformed), out, None, DT)
    gap = (stats.objective - e_star) / (reference.energy[0] - e_star)
    assert abs(gap) < 1e-6, f"{method}: relative energy gap {gap:.3g}"
    assert np.abs(out.positions() - q_star).max() < 1e-4


def iterations_to(energy, e_star, tol):
    gap = (np.asarray(energy) - e_star) / (energy[0] - e_star)
    hit = np.flatnonzero(gap < tol)
    return int(hit[0]) if hit.size else None


def test_chebyshev_auto_is_5x_faster_than_best_relaxed_jacobi(spot_tets):
    """spot_tets.vtk (TetGen), standard case at s = 1e4: automatic ρ/γ against a γ sweep."""
    vertices, tets = spot_tets
    rest = normalize(vertices)
    deformed = stretch_and_twist(rest)
    builder = frepd.ModelBuilder(gravity=(0, 0, 0))
    builder.add_solid(rest, tets, frepd.Material(stiffness=1e4, density=1000))
    model = builder.finalize("cpu", "float32")
    e_star = frepd.PDSolver(model, "direct", iterations=60).step(
        model.state(deformed), model.state(), None, DT).objective
    cheb = frepd.PDSolver(model, "chebyshev", iterations=150, check_every=1, history=True).step(
        model.state(deformed), model.state(), None, DT)
    n_cheb = iterations_to(cheb.energy, e_star, 1e-3)
    assert n_cheb is not None and n_cheb < 80
    _, gamma_star = frepd.PDSolver(model, "jacobi").parameters(DT)
    for gamma in (0.5 * gamma_star, 0.8 * gamma_star, gamma_star, 1.1 * gamma_star):
        jac = frepd.PDSolver(model, "jacobi", iterations=5 * n_cheb, gamma=gamma, check_every=1,
                           history=True).step(
            model.state(deformed), model.state(), None, DT)
        assert iterations_to(jac.energy, e_star, 1e-3) is None, f"Jacobi γ={gamma:.3f} reached 1e-3"


def test_guard_rescues_a_too_aggressive_rho(spot_tets):
    """Stiff material (s = 1e6) with the linear-optimal ρ: the energy rises for many iterations
    in a row; the guard restarts with a smaller ρ and converges further than without it."""
    rest = normalize(spot_tets[0])
    deformed = stretch_and_twist(rest)
    builder = frepd.ModelBuilder(gravity=(0, 0, 0))
    builder.add_solid(rest, spot_tets[1], frepd.Material(stiffness=1e6, density=1000))
    model = builder.finalize("cpu", "float32")
    mu_min, mu_max = frepd.PDSolver(model, "jacobi").spectrum(DT)
    rho = (mu_max - mu_min) / (mu_max + mu_min)
    runs = {}
    for guard in (True, False):
        solver = frepd.PDSolver(model, "chebyshev", iterations=300, rho=rho, guard=guard)
        runs[guard] = solver.step(model.state(deformed), model.state(), None, DT)
    assert runs[True].restarts >= 1 and runs[True].rho < rho
    assert runs[False].restarts == 0
    assert runs[True].objective < runs[False].objective


def test_step_statistics_are_complete(box_case):
    model, deformed, _, _ = box_case
    stats = frepd.PDSolver(model, "chebyshev", iterations=32, history=True).step(
        model.state(deformed), model.state(), None, DT)
    d = stats.to_dict()
    for key in ("iterations", "objective", "gradient_ratio", "rho", "gamma", "restarts", "local_ms", "global_ms"):
        assert key in d
    assert d["iterations"] == 32 and 0 < d["gradient_ratio"] < 1
    assert d["local_ms"] > 0 and d["global_ms"] > 0
    assert len(stats.energy) == 5  # checks at iterations 0, 8, 16, 24, 32
    assert stats.converged and not stats.failed and stats.reason is None


def test_manual_parameters_are_used(box_case):
    model, deformed, _, _ = box_case
    s = frepd.PDSolver(model, "chebyshev", iterations=16, rho=0.95, gamma=0.5, guard=False)
    stats = s.step(model.state(deformed), model.state(), None, DT)
    assert stats.rho == pytest.approx(0.95) and stats.gamma == pytest.approx(0.5)


def test_default_jacobi_is_never_unrelaxed(spot_tets):
    builder = frepd.ModelBuilder(gravity=(0, 0, 0))
    builder.add_solid(normalize(spot_tets[0]), spot_tets[1], frepd.Material(stiffness=1e5, density=1000))
    model = builder.finalize("cpu", "float32")
    solver = frepd.PDSolver(model, "jacobi")
    _, gamma = solver.parameters(DT)
    mu_min, mu_max = solver.spectrum(DT)
    assert mu_max > 3.0  # DESIGN §5: μmax ≈ 3.3 on spot, so γ = 1 would diverge
    assert gamma * mu_max < 2.0 and gamma == pytest.approx(2 / (mu_min + mu_max))
