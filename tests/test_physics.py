"""Pins, contact, momentum, rest-shape invariance, attachments, shells and determinism."""

import numpy as np
import pytest
from conftest import box_tets
from reference import random_rotation, strain_energy

import frepd

SOFT = frepd.Material(youngs_modulus=2e4, poisson_ratio=0.3, density=500)


def simulate(model, solver, steps, dt=1 / 60, state=None, control=None, time_control=False):
    a = state or model.state()
    b = model.state()
    control = control or model.control()
    stats = []
    for k in range(steps):
        if time_control:
            model.update_control(control, (k + 1) * dt)
        stats.append(solver.step(a, b, control, dt))
        a, b = b, a
    return a, stats


@pytest.mark.parametrize("method", ["chebyshev", "jacobi", "direct", "cg"])
def test_pins_stay_exactly_in_place(method):
    rest, tets = box_tets(3, size=(1.0, 0.2, 0.2))
    builder = frepd.ModelBuilder()
    builder.add_solid(rest, tets, SOFT)
    pinned = np.flatnonzero(rest[:, 0] < -0.49)
    builder.pin(pinned)
    model = builder.finalize("cpu", "float32")
    state, _ = simulate(model, frepd.PDSolver(model, method, iterations=16), 10)
    q = state.positions()
    assert np.array_equal(q[pinned], model.rest_positions[pinned].astype(np.float32).astype(np.float64))
    assert q[:, 1].min() < -0.05  # the free end sagged


@pytest.mark.parametrize("method", ["chebyshev", "jacobi", "direct", "cg"])
def test_animated_pins_follow_their_targets(method):
    rest, tets = box_tets(2)
    builder = frepd.ModelBuilder(gravity=(0, 0, 0))
    builder.add_solid(rest, tets, SOFT)
    builder.pin([0, 1])
    model = builder.finalize("cpu", "float64")
    control = model.control()
    targets = model.rest_positions.copy()
    targets[[0, 1]] += [0.0, 0.3, 0.0]
    control.set_pin_targets(targets)
    a, b = model.state(), model.state()
    frepd.PDSolver(model, method, iterations=8).step(a, b, control, 1 / 60)
    assert np.array_equal(b.positions()[[0, 1]], targets[[0, 1]])
    assert np.abs(b.positions()[2:] - model.rest_positions[2:]).max() > 1e-3  # and they pull the rest along


def falling_box(collider, offset=(0.0, 0.6, 0.0), steps=40, method="chebyshev", contact_offset=0.0):
    rest, tets = box_tets(2, size=(0.4, 0.4, 0.4))
    builder = frepd.ModelBuilder()
    builder.add_solid(rest + np.asarray(offset), tets, SOFT, contact_offset=contact_offset)
    collider(builder)
    model = builder.finalize("cpu", "float32")
    state, _ = simulate(model, frepd.PDSolver(model, method, iterations=16), steps)
    return state.positions()


CONTACT_TOLERANCE = 1e-5  # m: contact is the last projection of every iteration


def test_nothing_ends_below_the_ground():
    q = falling_box(lambda b: b.add_ground(0.0, friction=0.6))
    assert q[:, 1].min() >= -CONTACT_TOLERANCE
    assert q[:, 1].min() < 0.01  # it landed


@pytest.mark.parametrize("clearance", [0.0, 0.03])
def test_sphere_box_capsule_colliders_push_vertices_out(clearance):
    center = np.array([0.0, -0.3, 0.0])
    checks = {
        "sphere": (lambda b: b.add_sphere(center, 0.4), lambda q: np.linalg.norm(q - center, axis=1) - 0.4),
        "box": (lambda b: b.add_box(center, (0.5, 0.3, 0.5)),
                lambda q: np.max(np.abs(q - center) - [0.5, 0.3, 0.5], axis=1)),
        "capsule": (lambda b: b.add_capsule(center, 0.3, 0.4, rotation=[[0, -1, 0], [1, 0, 0], [0, 0, 1]]),
                    lambda q: np.hypot(np.maximum(np.abs(q[:, 0] - center[0]) - 0.4, 0),
                                       np.hypot(q[:, 1] - center[1], q[:, 2] - center[2])) - 0.3),
    }
    for name, (add, distance) in checks.items():
        q = falling_box(add, steps=25, contact_offset=clearance)
        assert distance(q).min() >= clearance - CONTACT_TOLERANCE, name
        assert q[:, 1].min() < 0.45, name  # it reached the collider
        assert distance(q).min() < clearance + 0.01, name  # and rests on it
        # on top of it, in one piece: no vertex pushed out through a side
        assert q[:, 1].min() > center[1] - 0.05 and np.ptp(q[:, 0]) < 0.45 and np.ptp(q[:, 2]) < 0.45, name


@pytest.mark.parametrize("method", ["chebyshev", "direct"])
def test_each_vertex_rests_its_own_contact_offset_above_the_ground(method):
    rest, tets = box_tets(2, size=(0.4, 0.4, 0.4))
    offsets = np.random.default_rng(5).uniform(0.0, 0.02, len(rest))  # the user's vertex order
    builder = frepd.ModelBuilder()
    builder.add_solid(rest + [0.0, 0.25, 0.0], tets, SOFT, contact_offset=offsets)
    builder.add_ground(0.0, friction=0.6)
    model = builder.finalize("cpu", "float32")  # Morton order: the offsets follow their vertices
    assert not np.array_equal(model.vertex_order, np.arange(len(rest)))
    q = simulate(model, frepd.PDSolver(model, method, iterations=32), 60)[0].positions()
    assert (q[:, 1] >= offsets - CONTACT_TOLERANCE).all()
    bottom = rest[:, 1] == rest[:, 1].min()
    assert np.abs(q[bottom, 1] - offsets[bottom]).max() < 1e-3  # resting on it, each at its own


def test_static_mesh_collider():
    import trimesh

    slab = trimesh.creation.box(extents=(2.0, 0.2, 2.0))
    q = falling_box(lambda b: b.add_mesh_collider(slab.vertices, slab.faces, query_radius=0.5))
    assert q[:, 1].min() >= 0.1 - 1e-4
    assert q[:, 1].min() < 0.12


def test_a_contact_offset_beyond_a_mesh_colliders_query_radius_only_reaches_that_far():
    """A vertex far from a small mesh collider falls freely, whatever its offset (a miss of the
    mesh query once counted as inside the mesh grown by an offset larger than the radius)."""
    import trimesh

    cube = trimesh.creation.box(extents=(0.02, 0.02, 0.02))
    far = falling_box(lambda b: (b.add_mesh_collider(cube.vertices + [5.0, 0.0, 0.0], cube.faces,
                                                     query_radius=0.02)), steps=5, contact_offset=0.05)
    free = falling_box(lambda b: None, steps=5)
    assert np.abs(far - free).max() < 1e-6  # no collider reaches it
    near = falling_box(lambda b: b.add_mesh_collider(cube.vertices * 40, cube.faces, query_radius=0.05),
                       steps=25, contact_offset=0.05)
    assert near[:, 1].min() >= 0.4 + 0.05 - 1e-4  # the slab top (y = 0.4) grown by the offset, beyond the radius


def test_free_flight_conserves_linear_momentum():
    rest, tets = box_tets(2)
    builder = frepd.ModelBuilder(gravity=(0, 0, 0))
    builder.add_solid(rest, tets, SOFT)
    model = builder.finalize("cpu", "float64")
    rng = np.random.default_rng(0)
    v0 = np.array([0.3, -0.2, 0.1]) + np.cross([0.0, 2.0, 1.0], rest) + 0.05 * rng.standard_normal(rest.shape)
    state = model.state(velocities=v0)
    p0 = (model.masses[:, None] * v0).sum(axis=0)
    end, _ = simulate(model, frepd.PDSolver(model, "direct", iterations=30), 20, state=state)
    p1 = (model.masses[:, None] * end.velocities()).sum(axis=0)
    assert np.abs(p1 - p0).max() < 1e-9 * np.abs(p0).max()


def test_rotated_rest_shape_has_zero_strain_energy():
    rest, tets = box_tets(3)
    builder = frepd.ModelBuilder(gravity=(0, 0, 0))
    builder.add_solid(rest, tets, frepd.Material(stiffness=1e6))
    model = builder.finalize("cpu", "float64")
    R = random_rotation(np.random.default_rng(7))
    q = rest @ R.T + [1.0, 2.0, 3.0]
    assert strain_energy(rest, tets, q, 1e6) < 1e-15
    stats = frepd.PDSolver(model, "chebyshev", iterations=4, history=True).step(model.state(q), model.state(), None,
                                                                            1 / 60)
    assert abs(stats.energy[0]) < 1e-15 and abs(stats.objective) < 1e-15


def test_objective_matches_independent_reference():
    rest, tets = box_tets(3)
    builder = frepd.ModelBuilder(gravity=(0, 0, 0))
    builder.add_solid(rest, tets, frepd.Material(stiffness=3e4))
    model = builder.finalize("cpu", "float64")
    q = rest * [1.2, 0.9, 1.0] + 0.02 * np.sin(7 * rest)
    stats = frepd.PDSolver(model, "jacobi", iterations=1, history=True).step(model.state(q), model.state(), None,
                                                                         1 / 60)
    assert stats.energy[0] == pytest.approx(strain_energy(rest, tets, q, 3e4), rel=1e-12)


def test_two_identical_runs_are_bitwise_identical():
    def run():
        rest, tets = box_tets(2, size=(0.4, 0.4, 0.4))
        builder = frepd.ModelBuilder()
        builder.add_solid(rest + [0, 0.3, 0], tets, SOFT)
        builder.add_ground(0.0)
        builder.add_attachment([0], stiffness=50.0, keyframes=[(0.0, rest[[0]] + [0, 0.3, 0]),
                                                                (0.5, rest[[0]] + [0.2, 0.5, 0])])
        model = builder.finalize("cpu", "float32")
        state, stats = simulate(model, frepd.PDSolver(model, "chebyshev", iterations=24), 15, time_control=True)
        return state.q.numpy(), state.v.numpy(), [s.objective for s in stats]

    a, b = run(), run()
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]


def test_keyframed_attachment_pulls_its_vertex():
    rest, tets = box_tets(2, size=(0.3, 0.3, 0.3))
    builder = frepd.ModelBuilder(gravity=(0, 0, 0))
    builder.add_solid(rest, tets, SOFT)
    goal = rest[[5]] + [0.5, 0.0, 0.0]
    builder.add_attachment([5], stiffness=1e4, keyframes=[(0.0, rest[[5]]), (0.25, goal)])
    model = builder.finalize("cpu", "float64")
    assert np.allclose(model.attachment_targets_at(0.125), rest[[5]] + [0.25, 0, 0])
    state, _ = simulate(model, frepd.PDSolver(model, "direct", iterations=20), 60, time_control=True)
    assert state.positions()[5, 0] > rest[5, 0] + 0.3


def test_shell_hangs_from_two_corners():
    n = 8
    xs = np.linspace(0, 1, n + 1)
    X = np.array([[x, 0.0, z] for z in xs for x in xs])
    idx = lambda i, j: j * (n + 1) + i  # noqa: E731
    F = []
    for j in range(n):
        for i in range(n):
            F += [(idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)), (idx(i, j), idx(i + 1, j + 1), idx(i, j + 1))]
    builder = frepd.ModelBuilder()
    builder.add_shell(X, np.array(F), frepd.Material(youngs_modulus=1e5, thickness=0.002, density=300))
    corners = [idx(0, 0), idx(n, 0)]
    builder.pin(corners)
    model = builder.finalize("cpu", "float32")
    assert model.group("bending") is not None and model.group("membrane").count == len(F)
    state, stats = simulate(model, frepd.PDSolver(model, "chebyshev", iterations=32), 20)
    q = state.positions()
    assert np.isfinite(q).all() and q[:, 1].min() < -0.1
    assert np.array_equal(q[corners], X[corners])
    # flat rest shape: zero bending curvature at rest
    assert np.allclose(model.group("bending").data["rest"], 0.0, atol=1e-12)


def test_a_shell_lies_half_its_thickness_above_the_ground():
    X = np.array([[0.0, 0.1, 0.0], [0.2, 0.1, 0.0], [0.0, 0.1, 0.2], [0.2, 0.1, 0.2]])
    builder = frepd.ModelBuilder()
    builder.add_shell(X, np.array([[0, 2, 1], [1, 2, 3]]), frepd.Material(youngs_modulus=1e5, thickness=0.006))
    builder.add_ground(0.0)
    model = builder.finalize("cpu", "float64")
    assert np.allclose(model.contact_offsets, 0.003)
    q = simulate(model, frepd.PDSolver(model, "direct", iterations=8), 40)[0].positions()
    assert np.allclose(q[:, 1], 0.003, atol=1e-6)
