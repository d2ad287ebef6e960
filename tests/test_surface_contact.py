"""Contact between bodies and within one body: forces against a finite-difference gradient of their
energy, stacking, friction between bodies, momentum in a collision, overflow, refused starts, graph
replay, each frame checked by the independent float64 checker (frepd.intersections)."""

import numpy as np
import pytest
import warp as wp

import frepd
from frepd.intersections import intersecting_pairs
from frepd.physics.surface_contact import ContactSettings
from frepd.scene.objects import box_grid
from frepd.solvers.pd.solver import PDSolver

BLOCK = box_grid((4, 2, 4), (0.2, 0.1, 0.2))
SOFT = frepd.Material(youngs_modulus=2e5, poisson_ratio=0.3, density=1000)
DEFAULT = ContactSettings()


def two_blocks(lift=0.0055, gravity=(0.0, -9.81, 0.0), settings=DEFAULT, precision="float32",
               offset=(0.03, 0.0, 0.02)):
    """A block on the ground and an identical one ``lift`` (m) above it, shifted by ``offset``."""
    V, T = BLOCK
    b = frepd.ModelBuilder(gravity=gravity)
    b.set_contact(settings)
    b.add_solid(V + [0.0, 0.05, 0.0], T, SOFT, name="lower")
    b.add_solid(V + np.asarray(offset) + [0.0, 0.15 + lift, 0.0], T, SOFT, name="upper")
    b.add_ground(0.0)
    return b.finalize("cpu", precision)


def run(model, solver, steps, dt=1 / 60, check=None):
    a, c = model.state(), model.state()
    stats = []
    for _ in range(steps):
        stats.append(solver.step(a, c, None, dt))
        a, c = c, a
        if check is not None:
            check(a)
    return a, stats


def no_crossing(model):
    def check(state):
        assert len(intersecting_pairs(state.positions(), model.surface_triangles)) == 0
    return check


def test_forces_are_minus_the_gradient_of_the_contact_energy():
    """float64, a tilted block pressed into another inside the contact margin: every force
    component against a central difference of the summed energy, and the forces sum to zero."""
    V, T = box_grid((2, 1, 2), (0.1, 0.05, 0.1))
    rng = np.random.default_rng(1)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    b = frepd.ModelBuilder(gravity=(0, 0, 0))
    b.set_contact(ContactSettings(friction=0.0, margin=8e-3))
    b.add_solid(V, T, SOFT, name="lower")
    upper = (V * 0.7) @ (np.eye(3) * 0.9 + 0.1 * R).T
    b.add_solid(upper + [0.01, 0.029 - upper[:, 1].min(), 0.005], T, SOFT, name="upper")  # 4 mm above
    model = b.finalize(precision="float64", vertex_order="none")
    contact = PDSolver(model, "jacobi", iterations=1).jobs.surface_contact
    q0 = model.rest_positions - model.origin
    contact.begin(wp.array(q0, dtype=wp.vec3d))

    def energy_and_force(q):
        contact.evaluate(wp.array(q - q0, dtype=wp.vec3d), 1 / 60)  # the iterate: the move from the start
        return contact.energy.numpy().sum(), contact.force.numpy().copy()

    _, force = energy_and_force(q0)
    active = np.flatnonzero(np.linalg.norm(force, axis=1))
    assert len(active) >= 8
    h, worst = 1e-7, 0.0
    for i in active:
        for k in range(3):
            plus, minus = q0.copy(), q0.copy()
            plus[i, k] += h
            minus[i, k] -= h
            gradient = (energy_and_force(plus)[0] - energy_and_force(minus)[0]) / (2 * h)
            worst = max(worst, abs(force[i, k] + gradient))
    assert worst < 1e-6 * np.abs(force).max()
    assert np.abs(force.sum(axis=0)).max() < 1e-9 * np.abs(force).max()


def test_a_block_dropped_on_a_block_rests_on_it_without_crossing():
    """The upper block falls 5.5 mm onto the lower one and rests on it: its top within 1 mm of the
    two heights, never a crossing triangle pair (it fell straight through without contact)."""
    model = two_blocks()
    state, stats = run(model, PDSolver(model, "chebyshev", iterations=64), 40, check=no_crossing(model))
    x = state.positions()
    n = len(BLOCK[0])
    assert abs(x[n:, 1].max() - 0.2) < 1e-3
    assert x[n:, 1].min() > 0.095  # on the lower block, not on the ground
    assert stats[-1].contact["pairs"] > 0 and stats[-1].contact["min_clearance"] > 0


def test_without_contact_the_block_falls_through():
    model = two_blocks(settings=ContactSettings(enabled=False))
    state, _ = run(model, PDSolver(model, "chebyshev", iterations=64), 30)
    assert state.positions()[len(BLOCK[0]):, 1].min() < 0.01
    assert len(intersecting_pairs(state.positions(), model.surface_triangles)) > 0


@pytest.mark.parametrize("method", ["jacobi", "direct", "direct+chebyshev", "cg"])
def test_every_global_step_keeps_the_blocks_apart(method):
    model = two_blocks()
    state, _ = run(model, PDSolver(model, method, iterations=32), 20, check=no_crossing(model))
    assert state.positions()[len(BLOCK[0]):, 1].min() > 0.09


@pytest.mark.slow
def test_a_collision_in_zero_gravity_conserves_momentum_and_gains_no_energy():
    """The upper block thrown at the lower one (no ground, no gravity, no damping), steps converged
    to 1e-4: the total momentum stays within 1 % of its start, the kinetic energy never rises, and
    the still block is pushed. (At a fixed 64 iterations the impact steps stop unconverged and
    lose a fifth of the momentum.)"""
    V, T = BLOCK
    b = frepd.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    b.add_solid(V, T, SOFT, name="still")
    b.add_solid(V + [0.0, 0.104, 0.0], T, SOFT, name="thrown")
    model = b.finalize("cpu", "float64")
    masses = model.masses
    velocity = np.zeros((model.particle_count, 3))
    velocity[len(V):, 1] = -0.3
    a, c = model.state(velocities=velocity), model.state()
    solver = PDSolver(model, "chebyshev", tolerance=1e-4, max_iterations=1024)
    momentum0 = (masses[:, None] * velocity).sum(axis=0)
    energy0 = 0.5 * (masses * (velocity ** 2).sum(axis=1)).sum()
    touched = False
    for _ in range(30):
        stats = solver.step(a, c, None, 1 / 120)
        a, c = c, a
        v = a.velocities()
        touched |= stats.contact["pairs"] > 0
        momentum = (masses[:, None] * v).sum(axis=0)
        assert np.linalg.norm(momentum - momentum0) <= 0.01 * np.linalg.norm(momentum0)
        assert 0.5 * (masses * (v ** 2).sum(axis=1)).sum() <= energy0 * (1 + 1e-6)
        assert len(intersecting_pairs(a.positions(), model.surface_triangles)) == 0
    assert touched
    assert a.velocities()[: len(V), 1].mean() < -0.01  # the still block was pushed


@pytest.mark.parametrize("degrees", [10.0, 30.0])
def test_friction_between_bodies_follows_coulomb(degrees):
    """A small block on a block on an incline (gravity tilted; the ground holds the lower block),
    μ = 0.3 between them, steps converged to 1e-4: at 10° (tan 10° = 0.18 < μ) it sticks, within
    0.1 mm over 0.25 s; at 30° it slides ½ a t² with Coulomb's a = g (sin θ - μ cos θ), within 5 %.
    (At a fixed 64 iterations the displacement bounds still carry part of the weight at the end of
    a step, and the friction of that part is missing: it creeps at 10°.)"""
    theta, dt, steps = np.radians(degrees), 1 / 120, 30
    V, T = box_grid((3, 1, 3), (0.15, 0.05, 0.15))
    U, S = box_grid((2, 1, 2), (0.08, 0.04, 0.08))
    stiff = frepd.Material(youngs_modulus=1e6, poisson_ratio=0.3, density=1000)
    b = frepd.ModelBuilder(gravity=(9.81 * np.sin(theta), -9.81 * np.cos(theta), 0.0))
    b.set_contact(ContactSettings(friction=0.3))
    b.add_solid(V + [0.0, 0.025, 0.0], T, stiff, name="lower")
    b.add_solid(U + [0.0, 0.0708, 0.0], S, stiff, name="upper")
    b.add_ground(0.0, friction=2.0)
    model = b.finalize("cpu", "float32")
    solver = PDSolver(model, "chebyshev", tolerance=1e-4, max_iterations=1024)
    n = len(V)
    state, _ = run(model, solver, steps, dt=dt, check=no_crossing(model))
    x = state.positions()
    slide = x[n:, 0].mean() - x[:n, 0].mean()
    coulomb = 0.5 * 9.81 * (np.sin(theta) - 0.3 * np.cos(theta)) * (steps * dt) ** 2
    if coulomb < 0:
        assert abs(slide) < 1e-4
    else:
        assert abs(slide - coulomb) < 0.05 * coulomb


def test_an_overflowing_candidate_list_is_reported():
    model = two_blocks(lift=0.0005, settings=ContactSettings(capacity=1))
    _, stats = run(model, PDSolver(model, "chebyshev", iterations=16), 2)
    assert stats[-1].contact["overflows"] > 0
    model = two_blocks(lift=0.0005)
    _, stats = run(model, PDSolver(model, "chebyshev", iterations=16), 2)
    assert stats[-1].contact["overflows"] == 0


@pytest.mark.parametrize("offset, words", [((0.05, -0.02, 0.0), "intersect"), ((0.0, -0.16, 0.0), "intersect")])
def test_an_intersecting_start_is_refused(offset, words):
    with pytest.raises(frepd.FrepdInputError, match=f"objects '(lower|upper)' and '(lower|upper)' {words}"):
        two_blocks(offset=offset)


def test_graph_replay_equals_eager_launches_bitwise_with_contacts():
    results = []
    for graph in (False, True):
        model = two_blocks(lift=0.002)
        state, stats = run(model, PDSolver(model, "chebyshev", use_graph=graph), 8)
        assert any(s.contact["pairs"] > 0 for s in stats)
        results.append(state.q.numpy())
    assert np.array_equal(results[0], results[1])


def test_a_lone_body_without_near_pairs_behaves_as_without_self_contact():
    """Self-contact on a block settling on the ground, nothing near itself: once at rest (the last
    10 of 30 steps) the same iterations per step, and the same shape within 1e-6 m, as with
    self-contact off (the bounds no longer hold, the forces are zeros)."""
    V, T = BLOCK
    results = []
    for self_contact in (True, False):
        b = frepd.ModelBuilder()
        b.set_contact(ContactSettings(self_contact=self_contact))
        b.add_solid(V + [0.0, 0.05, 0.0], T, SOFT, name="block")
        b.add_ground(0.0)
        model = b.finalize("cpu", "float64")
        state, stats = run(model, PDSolver(model, "chebyshev", tolerance=1e-3, max_iterations=256), 30)
        results.append((state.q.numpy(), [s.iterations for s in stats[-10:]], stats[-1].contact))
    assert np.abs(results[0][0] - results[1][0]).max() < 1e-6 and max(results[0][1]) <= max(results[1][1])
    assert results[0][2]["bound_hits"] == 0 and results[1][2] is None
