"""Global steps against the direct solver's fixed point (float64), the reference numbers of the
standard convergence test, failure handling, caches, convergence checks and the tolerance stop."""

import numpy as np
import pytest
from conftest import box_tets
from reference import strain_energy

import frepd
from frepd.bench.convergence import DT, normalize, stretch_and_twist
from frepd.physics.surface_contact import ContactSettings

ITERATIONS = {"jacobi": 3000, "chebyshev": 600, "direct+chebyshev": 200, "cg": 300}


def box_model(stiffness=1e4, precision="float64", n=3):
    rest, tets = box_tets(n, size=(1.0, 0.6, 0.4))
    builder = frepd.ModelBuilder(gravity=(0, 0, 0))
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest, tets, frepd.Material(stiffness=stiffness, density=1000))
    return builder.finalize("cpu", precision), stretch_and_twist(rest, 1.3, 0.8)


@pytest.fixture(scope="module")
def box_case():
    model, deformed = box_model()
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
    assert stats.converged and not stats.failed


@pytest.mark.parametrize("method", ["cg", "chebyshev"])
def test_iterative_steps_reach_direct_fixed_point_with_pins(method):
    """One end pinned (its rows eliminated from the system): the same fixed point as the direct step."""
    rest, tets = box_tets(3, size=(1.0, 0.6, 0.4))
    builder = frepd.ModelBuilder(gravity=(0, 0, 0))
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest, tets, frepd.Material(stiffness=1e4, density=1000))
    builder.pin(np.flatnonzero(rest[:, 0] < -0.49))
    model = builder.finalize("cpu", "float64")
    deformed = stretch_and_twist(rest, 1.3, 0.8)
    deformed[rest[:, 0] < -0.49] = rest[rest[:, 0] < -0.49]
    q_star = model.state()
    frepd.PDSolver(model, "direct", iterations=400).step(model.state(deformed), q_star, None, DT)
    out = model.state()
    stats = frepd.PDSolver(model, method, iterations=ITERATIONS[method], cg_iterations=20).step(
        model.state(deformed), out, None, DT)
    assert np.abs(out.positions() - q_star.positions()).max() < 1e-4 and stats.converged


@pytest.mark.parametrize("pinned", [False, True])
def test_one_cg_step_with_enough_inner_iterations_is_the_direct_step(pinned):
    """CG on A_ff δ_f = r_f run to convergence (200 inner iterations on 64 vertices) solves what the
    direct step factorises: one global step of each from the same start lands on the same iterate."""
    rest, tets = box_tets(3, size=(1.0, 0.6, 0.4))
    builder = frepd.ModelBuilder(gravity=(0, 0, 0))
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest, tets, frepd.Material(stiffness=1e4, density=1000))
    if pinned:
        builder.pin(np.flatnonzero(rest[:, 0] < -0.49))
    model = builder.finalize("cpu", "float64")
    deformed = stretch_and_twist(rest, 1.3, 0.8)
    outs = []
    for method in ("direct", "cg"):
        out = model.state()
        frepd.PDSolver(model, method, iterations=1, check_every=1, cg_iterations=200, coarse=False).step(
            model.state(deformed), out, None, DT)
        outs.append(out.positions())
    moved = np.abs(outs[0] - deformed).max()
    assert moved > 1e-3 and np.abs(outs[1] - outs[0]).max() < 1e-8 * moved


def iterations_to(energy, e_star, tol):
    gap = (np.asarray(energy) - e_star) / (energy[0] - e_star)
    hit = np.flatnonzero(gap < tol)
    return int(hit[0]) if hit.size else None


def spot_model(spot_tets, stiffness, precision):
    builder = frepd.ModelBuilder(gravity=(0, 0, 0))
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(normalize(spot_tets[0]), spot_tets[1], frepd.Material(stiffness=stiffness, density=1000))
    return builder.finalize("cpu", precision)


def test_design_reference_numbers_float64(spot_tets):
    """The standard convergence test (docs/design.md) at s = 1e5 on the bundled spot_tets.vtk: ε₀,
    ε*, and linear-ρ Chebyshev needs 99 / 130 / 174 iterations to a relative energy gap of 1e-2 / 1e-3 / 1e-4."""
    model = spot_model(spot_tets, 1e5, "float64")
    deformed = stretch_and_twist(normalize(spot_tets[0]))
    direct = frepd.PDSolver(model, "direct", iterations=80, history=True, check_every=1).step(
        model.state(deformed), model.state(), None, DT)
    assert direct.energy[0] == pytest.approx(1338.98, abs=0.005)
    assert direct.objective == pytest.approx(137.915, abs=0.0005)
    solver = frepd.PDSolver(model, "chebyshev", iterations=180, check_every=1, history=True, guard=False)
    mu_min, mu_max = solver.spectrum(DT)
    assert mu_max == pytest.approx(3.297, abs=5e-4) and mu_min == pytest.approx(0.000648, rel=2e-3)
    solver.set_parameters(rho=(mu_max - mu_min) / (mu_max + mu_min))
    cheb = solver.step(model.state(deformed), model.state(), None, DT)
    found = [iterations_to(cheb.energy, direct.objective, tol) for tol in (1e-2, 1e-3, 1e-4)]
    assert found == [99, 130, 174]


def test_chebyshev_auto_is_5x_faster_than_best_relaxed_jacobi(spot_tets):
    """spot_tets.vtk (TetGen), standard case at s = 1e4: automatic ρ/γ against a γ sweep."""
    model = spot_model(spot_tets, 1e4, "float32")
    deformed = stretch_and_twist(normalize(spot_tets[0]))
    e_star = frepd.PDSolver(model, "direct", iterations=60).step(
        model.state(deformed), model.state(), None, DT).objective
    cheb = frepd.PDSolver(model, "chebyshev", iterations=150, check_every=1, history=True).step(
        model.state(deformed), model.state(), None, DT)
    n_cheb = iterations_to(cheb.energy, e_star, 1e-3)
    assert n_cheb is not None and n_cheb < 80
    _, gamma_star = frepd.PDSolver(model, "jacobi").parameters(DT)
    for gamma in (0.5 * gamma_star, 0.8 * gamma_star, gamma_star, 1.1 * gamma_star):
        jac = frepd.PDSolver(model, "jacobi", iterations=5 * n_cheb, gamma=gamma, check_every=1,
                             history=True).step(model.state(deformed), model.state(), None, DT)
        assert iterations_to(jac.energy, e_star, 1e-3) is None, f"Jacobi γ={gamma:.3f} reached 1e-3"


def test_guard_rescues_a_too_aggressive_rho(spot_tets):
    """Stiff material (s = 1e6) with the linear-optimal ρ: the energy rises for many iterations
    in a row; the guard restarts with a smaller ρ and converges further than without it."""
    model = spot_model(spot_tets, 1e6, "float32")
    deformed = stretch_and_twist(normalize(spot_tets[0]))
    mu_min, mu_max = frepd.PDSolver(model, "jacobi").spectrum(DT)
    rho = (mu_max - mu_min) / (mu_max + mu_min)
    runs = {}
    for guard in (True, False):
        solver = frepd.PDSolver(model, "chebyshev", iterations=300, rho=rho, guard=guard)
        runs[guard] = solver.step(model.state(deformed), model.state(), None, DT)
    # each restart doubles 1 - ρ (quadruples it after a non-finite objective), from the float32 ρ it got
    restarts, rho32 = runs[True].restarts, float(np.float32(rho))
    assert restarts >= 1 and runs[True].rho > 0
    doublings = np.log2((1 - runs[True].rho) / (1 - rho32))
    assert abs(doublings - round(doublings)) < 0.01 and restarts <= round(doublings) <= 2 * restarts, doublings
    assert runs[False].restarts == 0
    assert runs[True].objective < runs[False].objective


def test_forced_divergence_keeps_the_best_iterate():
    """s = 1e6, ρ = 0.999, γ = 1.9 diverges to NaN; the step must return finite positions no worse
    than its start, say that it failed and why (guard off), or recover (guard on)."""
    model, deformed = box_model(stiffness=1e6, precision="float32")
    start = model.state(deformed)
    for guard in (False, True):
        solver = frepd.PDSolver(model, "chebyshev", iterations=200, rho=0.999, gamma=1.9, guard=guard,
                                history=True)
        out = model.state()
        stats = solver.step(start, out, None, DT)
        q, v = out.positions(), out.velocities()
        assert np.isfinite(q).all() and np.isfinite(v).all()
        assert stats.objective <= stats.energy[0]
        assert not np.isfinite(stats.energy).all() or max(stats.energy) > 10 * stats.energy[0]  # it did diverge
        if guard:
            assert stats.restarts >= 1 and (stats.rho < 0.999 or stats.gamma < 1.9)
        else:
            assert stats.failed and not stats.converged and "best iterate" in stats.reason
        # state_out holds exactly the iterate whose objective is reported: the objective of q
        # evaluated here in float64, ½ Σ s V ‖G - R‖² + ½ Σ m/h² ‖q - s‖² (s = the start: no velocity,
        # no gravity), agrees to float32 rounding
        rest, tets = box_tets(3, size=(1.0, 0.6, 0.4))
        q64 = q.astype(np.float64)
        inertia = 0.5 * (model.masses / DT**2 * ((q64 - deformed) ** 2).sum(axis=1)).sum()
        assert stats.objective == pytest.approx(strain_energy(rest, tets, q64, 1e6) + inertia, rel=1e-4)


def test_step_statistics_are_complete(box_case):
    model, deformed, _, _ = box_case
    # the local/global split is timed in eager launches (a captured graph runs them in one go)
    stats = frepd.PDSolver(model, "chebyshev", iterations=32, history=True, use_graph=False).step(
        model.state(deformed), model.state(), None, DT)
    d = stats.to_dict()
    for key in ("iterations", "objective", "gradient_ratio", "rho", "gamma", "restarts", "local_ms", "global_ms",
                "converged", "failed", "reason"):
        assert key in d
    assert d["iterations"] == 32 and 0 < d["gradient_ratio"] < 1
    assert d["local_ms"] > 0 and d["global_ms"] > 0
    assert len(stats.energy) == 5  # checks at iterations 0, 8, 16, 24, 32
    assert stats.converged and not stats.failed and stats.reason is None
    assert stats.objective == stats.energy[-1]


def test_chebyshev_with_rho_zero_is_relaxed_jacobi(box_case):
    """ω = 2/(2 - ρ²) = 1 for ρ = 0: the manual ρ reaches the schedule and changes nothing else."""
    model, deformed, _, _ = box_case
    outs = []
    for method, rho in (("chebyshev", 0.0), ("jacobi", "auto"), ("chebyshev", 0.9)):
        out = model.state()
        frepd.PDSolver(model, method, iterations=15, rho=rho, gamma=0.7).step(model.state(deformed), out, None, DT)
        outs.append(out.q.numpy())
    assert np.array_equal(outs[0], outs[1])
    assert np.abs(outs[2] - outs[1]).max() > 1e-4  # measured 7e-4: ρ = 0.9 accelerates


def test_spectrum_matches_a_dense_eigensolve():
    model, _ = box_model(n=2)
    A = model.system_matrix(DT).toarray()
    d = np.diag(A)
    w = np.linalg.eigvalsh(A / np.sqrt(np.outer(d, d)))
    mu_min, mu_max = frepd.PDSolver(model, "jacobi").spectrum(DT)
    assert mu_min == pytest.approx(w[0], rel=1e-9) and mu_max == pytest.approx(w[-1], rel=1e-9)


def test_check_every_does_not_change_the_iterates(box_case):
    model, deformed, _, _ = box_case
    outs = {}
    for every in (1, 8, 5):
        out = model.state()
        stats = frepd.PDSolver(model, "chebyshev", iterations=43, check_every=every, rho=0.6).step(
            model.state(deformed), out, None, DT)
        assert stats.restarts == 0 and not stats.failed
        outs[every] = out.q.numpy()
    assert np.array_equal(outs[1], outs[8]) and np.array_equal(outs[1], outs[5])


def test_tolerance_stops_early_at_the_same_objective(box_case):
    model, deformed, reference, _ = box_case
    e_star = reference.energy[-1]
    fixed = frepd.PDSolver(model, "chebyshev", iterations=400).step(model.state(deformed), model.state(), None, DT)
    for tol in (1e-2, 1e-4):
        solver = frepd.PDSolver(model, "chebyshev", iterations=400, tolerance=tol)
        stats = solver.step(model.state(deformed), model.state(), None, DT)
        assert stats.converged and stats.gradient_ratio <= tol
        assert stats.iterations % 8 == 0 and stats.iterations < 400
        gap = (stats.objective - fixed.objective) / (reference.energy[0] - e_star)
        assert 0 <= gap <= tol


def test_tolerance_odd_check_every_and_limit():
    """An odd check_every swaps the iterate buffers back; max_iterations bounds a step."""
    model, deformed = box_model()
    a = frepd.PDSolver(model, "chebyshev", iterations=400, tolerance=1e-3, check_every=3, rho=0.6)
    b = frepd.PDSolver(model, "chebyshev", iterations=400, check_every=3, rho=0.6)
    out_a = model.state()
    sa = a.step(model.state(deformed), out_a, None, DT)
    b.set_iterations(sa.iterations)
    out_b = model.state()
    b.step(model.state(deformed), out_b, None, DT)
    assert np.array_equal(out_a.q.numpy(), out_b.q.numpy())
    capped = frepd.PDSolver(model, "chebyshev", iterations=400, tolerance=1e-9, max_iterations=20)
    stats = capped.step(model.state(deformed), model.state(), None, DT)
    assert stats.iterations == 24 and not stats.converged  # 20 rounded up to a multiple of 8


def test_tuned_rho_is_keyed_by_iterations():
    model, _ = box_model(stiffness=1e5, precision="float32")
    solver = frepd.PDSolver(model, "chebyshev", iterations=8)
    short = solver.parameters(DT)
    solver.set_iterations(180)
    assert solver.parameters(DT) == frepd.PDSolver(model, "chebyshev", iterations=180).parameters(DT)
    assert solver.parameters(DT) != short


def test_set_parameters_equals_a_fresh_solver(box_case):
    model, deformed, _, _ = box_case
    solver = frepd.PDSolver(model, "chebyshev", iterations=30)
    solver.step(model.state(deformed), model.state(), None, DT)
    solver.set_parameters(rho=0.5, gamma=0.8)
    a, b = model.state(), model.state()
    solver.step(model.state(deformed), a, None, DT)
    frepd.PDSolver(model, "chebyshev", iterations=30, rho=0.5, gamma=0.8).step(model.state(deformed), b, None, DT)
    assert np.array_equal(a.q.numpy(), b.q.numpy())


def hanging_bar(precision="float32"):
    rest, tets = box_tets(3, size=(1.0, 0.2, 0.2))
    builder = frepd.ModelBuilder()
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest, tets, frepd.Material(youngs_modulus=3e4, density=500))
    builder.add_attachment([len(rest) - 1], stiffness=100.0)
    builder.pin(np.flatnonzero(rest[:, 0] < -0.49))
    return builder.finalize("cpu", precision), rest


@pytest.mark.parametrize("method", ["chebyshev", "direct", "cg"])
def test_model_changes_between_steps_equal_a_fresh_solver(method):
    model, rest = hanging_bar()
    solver = frepd.PDSolver(model, method, iterations=12)
    a, b = model.state(), model.state()
    solver.step(a, b, None, 1 / 60)
    model.set_pinned(np.flatnonzero(rest[:, 0] > 0.49))
    model.set_weights("strain", 2.0 * model.group("strain").weights)
    model.set_attachments([0], [50.0])
    mine, fresh = model.state(), model.state()
    solver.step(b, mine, None, 1 / 60)
    frepd.PDSolver(model, method, iterations=12).step(b, fresh, None, 1 / 60)
    assert np.array_equal(mine.q.numpy(), fresh.q.numpy())
    assert not np.array_equal(mine.q.numpy(), b.q.numpy())


def test_numpy_scalars_are_accepted_and_bad_values_refused(box_case):
    model, deformed, _, _ = box_case
    solver = frepd.PDSolver(model, "chebyshev", iterations=np.int64(16), check_every=np.int32(4))
    stats = solver.step(model.state(deformed), model.state(), None, np.float32(DT))
    assert stats.iterations == 16
    for bad in ({"iterations": 2.5}, {"iterations": True}, {"check_every": 0}, {"tolerance": 1.5}):
        with pytest.raises(frepd.FrepdInputError):
            frepd.PDSolver(model, "chebyshev", **bad)
    with pytest.raises(frepd.FrepdInputError):
        solver.step(model.state(), model.state(), None, np.float64("nan"))


@pytest.mark.parametrize("method", ["direct", "chebyshev"])
def test_resting_object_needs_few_iterations_with_a_tolerance(method):
    """A box dropped on the ground needs the most iterations at the impact, few once it rests
    (the first iterate moves the body with its held vertices instead of sinking it by h²g;
    measured: direct 0-8, Chebyshev 0-16, both 32 before), and such a step ends where a fixed-K
    step does."""
    rest, tets = box_tets(3, size=(0.4, 0.4, 0.4))
    builder = frepd.ModelBuilder()
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest + [0.0, 0.2, 0.0], tets, frepd.Material(youngs_modulus=1e5, density=500))
    builder.add_ground(0.0, friction=0.5)
    model = builder.finalize("cpu", "float32")
    solver = frepd.PDSolver(model, method, iterations=64, tolerance=1e-2)
    a, b = model.state(), model.state()
    used = []
    for _ in range(45):
        stats = solver.step(a, b, None, 1 / 60)
        assert stats.converged and not stats.failed
        used.append(stats.iterations)
        a, b = b, a
    assert max(used[-30:]) <= 16
    assert a.positions()[:, 1].min() > -1e-5 and np.abs(a.velocities()).max() < 5e-3  # at rest
    fixed_out, tol_out = model.state(), model.state()
    fixed = frepd.PDSolver(model, method, iterations=64).step(a, fixed_out, None, 1 / 60)
    tol = solver.step(a, tol_out, None, 1 / 60)
    assert tol.objective - fixed.objective <= 1e-2 * abs(fixed.objective)
    assert np.abs(tol_out.positions() - fixed_out.positions()).max() < 1e-4  # m; the box is 0.4 m


def test_fused_strain_volume_launch_equals_two_launches():
    """A tet with strain and volume constraints (E/ν material) is one launch of the fused kernel;
    its slots and energies equal the separate strain and volume projections (float64), on a
    configuration where the volume bounds are active (stretched and compressed tets)."""
    import warp as wp

    from frepd.solvers.pd.launches import RecordedLaunches
    from frepd.solvers.pd.local_step import LocalStep

    rest, tets = box_tets(2, size=(1.0, 0.6, 0.4))
    builder = frepd.ModelBuilder(gravity=(0, 0, 0))
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest, tets, frepd.Material(youngs_modulus=1e5, poisson_ratio=0.45, density=1000))
    model = builder.finalize("cpu", "float64")
    assert model.fused_kinds == {"strain": "volume"}
    q = stretch_and_twist(rest, 1.3, 0.8) + np.random.default_rng(3).normal(0, 0.05, rest.shape)
    results = []
    for fuse in (True, False):
        slots = wp.zeros(max(model.slot_count, 1), dtype=model.types.Vec3, device=model.device)
        energy = wp.zeros(model.constraint_count, dtype=model.types.Real, device=model.device)
        step = LocalStep(model, RecordedLaunches(model.device), slots, energy, fuse=fuse)
        start = model.state(q).q
        step.run(start, wp.zeros_like(start), model.control())
        results.append((slots.numpy(), energy.numpy()))
    (fused_slots, fused_energy), (slots, energy) = results
    volume = model.group("volume")
    assert volume.count == model.group("strain").count and np.any(energy[-volume.count:] > 0)
    np.testing.assert_allclose(fused_energy, energy, rtol=1e-10, atol=1e-12 * energy.max())
    np.testing.assert_allclose(fused_slots, slots, rtol=1e-10, atol=1e-10 * np.abs(slots).max())


@pytest.mark.parametrize("tolerance", [None, 1e-2])
@pytest.mark.parametrize("method", ["chebyshev", "jacobi"])
def test_cpu_graph_equals_eager_launches(method, tolerance):
    """On the CPU the loop replays Warp's recorded operation stream (with a tolerance: the
    ``capture_while`` loop); it gives bitwise what the eager launches give, steps after step, on
    a box dropped onto the ground with friction (the fused combine + contact) and pins."""
    rest, tets = box_tets(3, size=(0.4, 0.4, 0.4))
    builder = frepd.ModelBuilder()
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest + [0.0, 0.21, 0.0], tets, frepd.Material(youngs_modulus=1e5, density=500))
    builder.add_ground(0.0, friction=0.5)
    builder.pin([0])
    model = builder.finalize("cpu", "float32")
    runs = {}
    for graph in (True, False):
        solver = frepd.PDSolver(model, method, iterations=24, tolerance=tolerance, use_graph=graph, history=True)
        a, b = model.state(), model.state()
        stats = []
        for _ in range(12):
            stats.append(solver.step(a, b, None, 1 / 60))
            a, b = b, a
        runs[graph] = (a.q.numpy(), a.v.numpy(), [s.energy for s in stats], [s.iterations for s in stats])
        assert (len(solver.graphs) > 0) == graph
    assert a.positions()[:, 1].min() < 0.02  # it reached the ground
    (q_graph, v_graph, *histories_graph), (q_eager, v_eager, *histories_eager) = runs[True], runs[False]
    assert np.array_equal(q_graph, q_eager) and np.array_equal(v_graph, v_eager)
    assert histories_graph == histories_eager  # every check's objective, iterations per step


def test_graph_captured_only_for_states_that_come_again():
    """A step from fresh states runs eagerly (no capture that would never be replayed); the same
    pair of states the second time is captured and replayed, bitwise the same result."""
    rest, tets = box_tets(2)
    builder = frepd.ModelBuilder(gravity=(0.0, -9.81, 0.0))
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest, tets, frepd.Material(youngs_modulus=1e5, density=500))
    builder.pin([0])
    model = builder.finalize("cpu", "float32")
    solver = frepd.PDSolver(model, "chebyshev", iterations=16)
    results, kept = [], []  # kept: no freed array's address comes back as a "new" state's
    for _ in range(3):
        kept.append((model.state(), model.state()))
        solver.step(*kept[-1], None, 1 / 60)
        results.append(kept[-1][1].q.numpy())
    assert len(solver.graphs) == 0  # new arrays every step: never captured
    a, b = model.state(), model.state()
    for count in (0, 1, 1):
        solver.step(a, b, None, 1 / 60)
        assert len(solver.graphs) == count
        results.append(b.q.numpy())
    assert all(np.array_equal(r, results[0]) for r in results)
