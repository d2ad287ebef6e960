"""The affine coarse correction of the Jacobi-type steps: against a dense float64 Galerkin solve,
its effect on the objective, and a stiff solid on the ground staying stiff under Chebyshev."""

import numpy as np
import pytest
import scipy.sparse.csgraph as csgraph
import warp as wp
from conftest import box_tets
from hypothesis import given, settings
from hypothesis import strategies as st

import frepd
from frepd.physics.surface_contact import ContactSettings
from frepd.solvers.pd.coarse import CoarseCorrection
from frepd.solvers.pd.launches import RecordedLaunches

DT = 1 / 60


def two_boxes(precision="float64", device="cpu", shifts=(0.0, 2.0)):
    builder = frepd.ModelBuilder()
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    for shift in shifts:
        rest, tets = box_tets(3, size=(0.5, 1.0, 0.4))
        builder.add_solid(rest + [shift, 0.6, 0.0], tets, frepd.Material(youngs_modulus=1e6, density=1000))
    # the coarse correction is driven with device arrays in the model's internal order, built
    # from the host (user-order) arrays: the user's order keeps the two the same
    return builder.finalize(device, precision, vertex_order="none")


def affine_basis(model, vertices):
    x = model.rest_positions[vertices]
    w = model.masses[vertices]
    c = (w[:, None] * x).sum(0) / w.sum()
    return np.hstack([np.ones((len(x), 1)), x - c])


def test_coarse_move_is_the_galerkin_solution_and_lowers_the_objective():
    model = two_boxes()
    n, rng = model.particle_count, np.random.default_rng(3)
    A = model.system_matrix(DT).toarray()
    D = np.diag(A)
    q = model.rest_positions + 0.01 * rng.standard_normal((n, 3))
    b = A @ (model.rest_positions + 0.02 * rng.standard_normal((n, 3)))
    increment = (b - A @ q) / D[:, None]
    held = np.zeros(n, dtype=np.int32)
    held[:5] = 1  # a few vertices of the first box held by contact, none of the second
    dev = model.device
    arrays = [wp.array(v, dtype=model.types.Vec3, device=dev) for v in (q, increment)]
    coarse = CoarseCorrection(model, RecordedLaunches(dev))
    coarse.prepare()
    coarse.apply(*arrays, wp.array(held, dtype=wp.int32, device=dev), DT)
    moved, moved_increment = (a.numpy() for a in arrays)

    first = np.arange(n // 2)
    free = first[held[first] == 0]
    W = affine_basis(model, first)[held[first] == 0]
    r = b - A @ q
    delta = np.zeros((n, 3))
    delta[free] = W @ np.linalg.solve(W.T @ A[np.ix_(free, free)] @ W, W.T @ r[free])
    assert np.abs(moved - q - delta).max() < 1e-9 * max(np.abs(delta).max(), 1e-3)
    assert np.abs(delta).max() > 1e-4  # the test moves something
    is_free = held == 0  # the Jacobi increment of the moved iterate; held vertices keep theirs
    assert np.abs(moved_increment - (b - A @ moved) / D[:, None])[is_free].max() < 1e-9
    assert np.all(moved_increment[~is_free] == increment[~is_free])
    assert np.all(moved[n // 2:] == q[n // 2:])  # no held vertex: the second box is left alone

    def objective(x):
        return 0.5 * np.sum(x * (A @ x)) - np.sum(b * x)

    assert objective(moved) < objective(q)
    # no other affine move of the free vertices does better
    for _ in range(5):
        trial = moved.copy()
        trial[free] += W @ (1e-3 * rng.standard_normal((4, 3)))
        assert objective(trial) > objective(moved)


def reference_correction(model, increment, held, dt):
    """δ = Φ (ΦᵀAΦ)⁻¹ Φᵀ r per object (dense, float64; r = D δ̂, the residual behind the Jacobi
    increment δ̂), zero for an object held at fewer than three vertices (none included), and the
    moved iterate's Jacobi increment δ̂ - D⁻¹ A δ at the free vertices."""
    A = model.system_matrix(dt).toarray()
    D = np.diag(A)
    r = increment * D[:, None]
    objects, object_of = csgraph.connected_components(model.stiffness_matrix, directed=False)
    delta = np.zeros_like(increment)
    for o in range(objects):
        vertices = np.flatnonzero(object_of == o)
        free = vertices[held[vertices] == 0]
        if len(vertices) - len(free) >= 3:
            W = affine_basis(model, vertices)[held[vertices] == 0]
            delta[free] = W @ np.linalg.solve(W.T @ A[np.ix_(free, free)] @ W, W.T @ r[free])
    moved_increment = np.where(held[:, None] == 0, increment - (A @ delta) / D[:, None], increment)
    return delta, moved_increment


def held_sets(count):
    """Draw a held set (the first third of them pinned, the rest in contact) of at most half of
    each of three boxes of ``count`` vertices; a box may have none (then it is not moved)."""
    box = st.lists(st.integers(0, count - 1), max_size=count // 2, unique=True)
    return st.tuples(box, box, box)


BOX_VERTICES = 4**3


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.gpu)])
@settings(max_examples=15, deadline=None)
@given(first=held_sets(BOX_VERTICES), second=held_sets(BOX_VERTICES))
def test_coarse_correction_matches_a_float64_galerkin_solve(device, first, second):
    """Two corrections in a row with other held sets (pinned and in contact) on three boxes: each
    equals the dense solve to ~1e-10 relative, and leaves no vertex marked near a held one."""
    model = two_boxes(device=device, shifts=(0.0, 2.0, 4.0))
    n, rng = model.particle_count, np.random.default_rng(len(first[0]) + 7 * len(second[1]))
    coarse = CoarseCorrection(model, RecordedLaunches(model.device))
    q = model.rest_positions + 0.01 * rng.standard_normal((n, 3))
    for boxes in (first, second):
        held = np.zeros(n, dtype=np.int32)
        for b, vertices in enumerate(boxes):
            held[b * BOX_VERTICES + np.asarray(vertices, dtype=np.int64)] = 1
        held_indices = np.flatnonzero(held)
        pinned = held_indices[: len(held_indices) // 3]
        model.set_pinned(pinned)
        contact = held.copy()
        contact[pinned] = 0
        increment = 0.02 * rng.standard_normal((n, 3))
        arrays = [wp.array(v, dtype=model.types.Vec3, device=model.device) for v in (q, increment)]
        coarse.prepare()
        coarse.apply(*arrays, wp.array(contact, dtype=wp.int32, device=model.device), DT)
        delta, moved_increment = reference_correction(model, increment, held, DT)
        scale = max(np.abs(delta).max(), 1e-3)
        assert np.abs(arrays[0].numpy() - q - delta).max() < 1e-10 * scale
        change = max(np.abs(moved_increment - increment).max(), 1e-3)
        assert np.abs(arrays[1].numpy() - moved_increment).max() < 1e-10 * change
        assert not coarse.near_held.numpy().any()
        q = arrays[0].numpy()


def test_float32_correction_is_the_galerkin_solve_to_float32_rounding():
    model = two_boxes("float32")
    n, rng = model.particle_count, np.random.default_rng(5)
    held = np.zeros(n, dtype=np.int32)
    held[rng.choice(n // 2, 12, replace=False)] = 1  # the second box holds nothing
    q = (model.rest_positions + 0.01 * rng.standard_normal((n, 3))).astype(np.float32)
    increment = (0.02 * rng.standard_normal((n, 3))).astype(np.float32)
    arrays = [wp.array(v, dtype=model.types.Vec3, device=model.device) for v in (q, increment)]
    coarse = CoarseCorrection(model, RecordedLaunches(model.device))
    coarse.prepare()
    coarse.apply(*arrays, wp.array(held, dtype=wp.int32, device=model.device), DT)
    delta, _ = reference_correction(model, increment.astype(np.float64), held, DT)
    assert np.abs(delta).max() > 1e-3
    assert np.abs(arrays[0].numpy() - q - delta).max() < 1e-4 * np.abs(delta).max()


def tall_block_on_ground(coarse: bool, youngs_modulus: float = 1e9):
    rest, tets = box_tets(6, size=(0.3, 1.0, 0.3))
    rest = rest - rest.min(0) + [0.0, 0.01, 0.0]
    builder = frepd.ModelBuilder()
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest, tets, frepd.Material(youngs_modulus=youngs_modulus, poisson_ratio=0.3, density=1000))
    builder.add_ground(0.0, friction=0.5)
    model = builder.finalize("cpu")
    solver = frepd.PDSolver(model, "chebyshev", iterations=64, coarse=coarse)
    a, b = model.state(), model.state()
    for _ in range(30):  # 3 s at a step of 0.1 s (the Chebyshev step alone crushes it to ~40 %)
        solver.step(a, b, None, 0.1)
        a, b = b, a
    q = a.positions()
    edges = np.stack([q[tets[:, k]] - q[tets[:, 0]] for k in (1, 2, 3)], 2)
    rest_edges = np.stack([rest[tets[:, k]] - rest[tets[:, 0]] for k in (1, 2, 3)], 2)
    inverted = int((np.linalg.det(edges) * np.sign(np.linalg.det(rest_edges)) <= 0).sum())
    return (q[:, 1].max() - q[:, 1].min()) / (rest[:, 1].max() - rest[:, 1].min()), q, inverted


def test_stiff_block_on_the_ground_stays_stiff():
    ratio, q, inverted = tall_block_on_ground(coarse=True)
    assert 0.95 <= ratio <= 1.05
    assert inverted == 0
    assert q[:, 1].min() > -1e-3
