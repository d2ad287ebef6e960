"""Vertex reordering at ModelBuilder.finalize changes nothing a user sees: the same results (float64,
to rounding) as the model built in the user's order, every input and output in the user's
vertex order, and the internal order really is a permutation with better locality."""

import contextlib

import numpy as np
import pytest
from conftest import box_tets

import frepd
from frepd.errors import FrepdInputError
from frepd.physics.builder import ModelBuilder
from frepd.run import run_scene
from frepd.scene import load_scene
from frepd.scene.sim import SceneSim

DT = 1 / 60
ORDERS = ("morton", "rcm")
ELASTIC = frepd.Material(youngs_modulus=1e5, poisson_ratio=0.3, density=1000)


def shuffled(X: np.ndarray, T: np.ndarray, seed: int = 0):
    """The mesh with its vertices and tets in a random order (the worst case for locality)."""
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(X))
    rank = np.argsort(perm)
    return X[perm], rank[T][rng.permutation(len(T))]


def assert_same(a: np.ndarray, b: np.ndarray, rtol: float = 1e-10):
    assert a.shape == b.shape
    assert np.abs(a - b).max() <= rtol * np.abs(b).max(), np.abs(a - b).max() / np.abs(b).max()


def box_on_ground():
    """A shuffled soft box just above the ground, one end pinned: it sags onto the ground."""
    X, T = shuffled(*box_tets(4, size=(1.0, 0.3, 0.3)))
    return X + [0.0, 0.16, 0.0], T, np.flatnonzero(X[:, 0] < -0.49)


def spot_on_ground(spot_tets):
    """Spot standing 5 mm above the ground, hung by the top of its head."""
    V, T = spot_tets
    V = V - [0.0, V[:, 1].min() - 0.005, 0.0]
    return V, T, np.flatnonzero(V[:, 1] > V[:, 1].max() - 0.1)


def simulate(X, T, pins, order, method, steps=4):
    builder = ModelBuilder()
    builder.add_solid(X, T, ELASTIC)
    builder.pin(pins)
    builder.add_ground(0.0)
    model = builder.finalize("cpu", "float64", vertex_order=order)
    solver = frepd.PDSolver(model, method, iterations=32)
    a, b = model.state(), model.state()
    control = model.control()
    for _ in range(steps):
        solver.step(a, b, control, DT)
        a, b = b, a
    return model, solver, a


@pytest.mark.slow
@pytest.mark.parametrize("method", ["direct", "chebyshev"])
@pytest.mark.parametrize("mesh", ["box", "spot"])
def test_reordered_models_give_the_unreordered_results(method, mesh, spot_tets):
    X, T, pins = box_on_ground() if mesh == "box" else spot_on_ground(spot_tets)
    model, solver, reference = simulate(X, T, pins, "none", method)
    q0, v0 = reference.positions(), reference.velocities()
    assert q0[:, 1].min() < 1e-3 and np.abs(v0).max() > 0.1  # it fell onto the ground, in motion
    for order in ORDERS:
        m, s, state = simulate(X, T, pins, order, method)
        assert not np.array_equal(m.vertex_order, np.arange(len(X)))
        assert s.parameters(DT) == pytest.approx(solver.parameters(DT), rel=1e-9)  # the tuning sees one model
        assert_same(state.positions(), q0)
        assert_same(state.velocities(), v0)
        assert np.array_equal(state.positions()[pins], X[pins])  # hard pins, by the user's index


def pins_and_attachments(order):
    """Pins and attachments given by user indices at build and changed afterwards, pin targets
    moved and attachment targets keyframed: positions after a few direct steps (float64)."""
    X, T = shuffled(*box_tets(3))
    builder = ModelBuilder()
    builder.add_solid(X, T, ELASTIC)
    builder.pin(np.flatnonzero(X[:, 0] < -0.49))
    left = np.flatnonzero(X[:, 0] > 0.49)
    builder.add_attachment(left, 1e3, keyframes=[(0.0, X[left]), (0.1, X[left] + [0.0, 0.1, 0.0])])
    model = builder.finalize("cpu", "float64", vertex_order=order)
    pins = np.flatnonzero(X[:, 1] < -0.49)
    model.set_pinned(pins)
    attached = np.flatnonzero(X[:, 1] > 0.49)[: len(left)]
    model.set_attachments(attached, np.linspace(1e2, 1e3, len(left)))
    control = model.control()
    targets = model.rest_positions.copy()
    targets[pins] += [0.05, 0.0, 0.0]
    control.set_pin_targets(targets)
    solver = frepd.PDSolver(model, "direct", iterations=8)
    a, b = model.state(), model.state()
    for k in range(4):
        model.update_control(control, (k + 1) * DT)
        solver.step(a, b, control, DT)
        a, b = b, a
    return model, pins, attached, targets, a.positions()


def test_pins_and_attachments_take_user_indices():
    _, _, _, _, q0 = pins_and_attachments("none")
    for order in ORDERS:
        model, pins, attached, targets, q = pins_and_attachments(order)
        assert_same(q, q0)
        assert np.array_equal(q[pins], targets[pins])
        mask = np.zeros(model.particle_count, bool)
        mask[pins] = True
        assert np.array_equal(model.pinned_mask, mask)
        assert np.array_equal(model.free_indices, np.flatnonzero(~mask))
        assert np.array_equal(model.attachment_vertices, attached)
        assert np.array_equal(model.internal_pinned_mask, mask[model.vertex_order])


@contextlib.contextmanager
def built_in_user_order():
    """ModelBuilder.finalize with vertex_order="none" while the block runs (SceneSim calls it)."""
    finalize = ModelBuilder.finalize
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(ModelBuilder, "finalize", lambda self, *a, **k: finalize(self, *a, **k, vertex_order="none"))
        yield


SCENE = {"simulation.precision": "float64", "solver.iterations": 16, "output.video": False,
         "output.checkpoint_every": 0, "output.meshes": {"every": 1, "level": 1}}


def obj_mesh(path):
    """Vertex positions (V×3) and the face lines of an exported OBJ file."""
    lines = path.read_text().splitlines()
    return (np.array([line.split()[1:4] for line in lines if line.startswith("v ")], dtype=float),
            [line for line in lines if line.startswith("f ")])


def grabbed_beam():
    """beam-twist with a grab of user vertex 80 for 3 frames: positions, the grabbed point, the
    surface vertex nearest a point, and a checkpoint."""
    sim = SceneSim(load_scene("beam-twist", SCENE), grab_slots=1)
    slot = sim.grab(80, sim.positions()[80] + [0.0, 0.05, 0.0], stiffness=1e3)
    for _ in range(3):
        sim.step_frame()
    return sim, sim.positions(), sim.grab_position(slot), sim.nearest_surface_vertex(sim.positions()[42] + 1e-4)


def test_scene_grabs_exports_and_checkpoints_are_in_the_user_order(tmp_path):
    with built_in_user_order():
        _, q0, grabbed0, nearest0 = grabbed_beam()
        run_scene(load_scene("beam-twist", SCENE), tmp_path / "none", frames=3)
    sim, q, grabbed, nearest = grabbed_beam()
    assert not np.array_equal(sim.model.vertex_order, np.arange(sim.model.particle_count))
    assert_same(q, q0)
    assert_same(grabbed, grabbed0)
    assert nearest == nearest0 == 42
    run_scene(load_scene("beam-twist", SCENE), tmp_path / "morton", frames=3)
    states = [np.load(tmp_path / run / "states.npz")["frames"] for run in ("none", "morton")]
    assert_same(states[1], states[0])
    meshes = sorted(p.name for p in (tmp_path / "none" / "meshes").iterdir())
    assert meshes and meshes == sorted(p.name for p in (tmp_path / "morton" / "meshes").iterdir())
    for name in meshes:
        (v0, f0), (v, f) = (obj_mesh(tmp_path / run / "meshes" / name) for run in ("none", "morton"))
        assert f == f0 and len(v0) > 0
        assert_same(v, v0)
    # a checkpoint holds the user's order and resumes bit for bit
    data = sim.checkpoint()
    assert np.array_equal(data["q"], sim.positions())
    again = SceneSim(load_scene("beam-twist", SCENE), grab_slots=1)
    again.restore(data)
    sim.step_frame()
    again.step_frame()
    assert np.array_equal(again.positions(), sim.positions())


def test_the_internal_order_is_a_permutation_and_the_user_arrays_are_unchanged():
    X, T = shuffled(*box_tets(3))

    def build(order):
        builder = ModelBuilder()
        builder.add_solid(X, T, ELASTIC)
        return builder.finalize("cpu", "float64", vertex_order=order)

    plain = build("none")
    for order in ORDERS:
        model = build(order)
        n = model.particle_count
        assert np.array_equal(np.sort(model.vertex_order), np.arange(n))
        assert np.array_equal(model.vertex_rank[model.vertex_order], np.arange(n))
        assert np.count_nonzero(model.vertex_order != np.arange(n)) > 0.9 * n
        assert np.array_equal(model.internal_rest_positions, X[model.vertex_order])
        assert np.array_equal(model.state().q.numpy(), X[model.vertex_order])
        for name in ("rest_positions", "masses", "tets", "surface_triangles", "pinned_mask", "free_indices"):
            assert np.allclose(getattr(model, name), getattr(plain, name), rtol=1e-14, atol=0), name
        assert abs(model.stiffness_matrix - plain.stiffness_matrix).max() < 1e-12 * abs(plain.stiffness_matrix).max()
        strain = model.group("strain")  # the same tets (each keeps its vertex sequence), renamed and re-sorted
        assert sorted(map(tuple, model.vertex_order[strain.vertices])) == sorted(map(tuple, plain.tets))
        assert np.array_equal(model.group("volume").vertices, strain.vertices)
        assert model.fused_kinds == {"strain": "volume"}  # the fused projection still applies


def test_morton_and_rcm_improve_locality():
    """Mean and largest index distance over tet edges, internal vs the shuffled user order (box
    n=6: measured 108 → 32 mean for Morton, 339 → 50 largest for RCM)."""
    X, T = shuffled(*box_tets(6))
    edges = [(a, b) for a in range(4) for b in range(a + 1, 4)]

    def distances(tets):
        return np.concatenate([np.abs(tets[:, a] - tets[:, b]) for a, b in edges])

    for order in ORDERS:
        builder = ModelBuilder()
        builder.add_solid(X, T, ELASTIC)
        model = builder.finalize("cpu", "float64", vertex_order=order)
        user, internal = distances(model.tets), distances(model.group("strain").vertices)
        assert internal.mean() < user.mean() / 3
        if order == "rcm":
            assert internal.max() < user.max() / 4


def test_unknown_vertex_order_is_refused():
    X, T = box_tets(1)
    builder = ModelBuilder()
    builder.add_solid(X, T, ELASTIC)
    with pytest.raises(FrepdInputError, match="vertex_order 'hilbert'.*morton, rcm, none"):
        builder.finalize("cpu", vertex_order="hilbert")
