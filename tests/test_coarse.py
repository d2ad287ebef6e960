"""The affine coarse correction of the Jacobi-type steps: against a dense float64 Galerkin solve,
its effect on the objective, and a stiff solid on the ground staying stiff under Chebyshev."""

import numpy as np
import warp as wp
from conftest import box_tets

import frepd
from frepd.solvers.pd.coarse import CoarseCorrection
from frepd.solvers.pd.launches import RecordedLaunches

DT = 1 / 60


def two_boxes(precision="float64"):
    builder = frepd.ModelBuilder()
    for shift in (0.0, 2.0):
        rest, tets = box_tets(3, size=(0.5, 1.0, 0.4))
        builder.add_solid(rest + [shift, 0.6, 0.0], tets, frepd.Material(youngs_modulus=1e6, density=1000))
    return builder.finalize("cpu", precision)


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
    q_hat = q + (b - A @ q) / D[:, None]
    held = np.zeros(n, dtype=np.int32)
    held[:5] = 1  # a few vertices of the first box held by contact, none of the second
    dev = model.device
    arrays = [wp.array(v, dtype=model.types.Vec3, device=dev) for v in (q, q_hat)]
    coarse = CoarseCorrection(model, RecordedLaunches(dev))
    coarse.prepare()
    coarse.apply(*arrays, wp.array(held, dtype=wp.int32, device=dev), DT)
    moved, moved_hat = (a.numpy() for a in arrays)

    first = np.arange(n // 2)
    free = first[held[first] == 0]
    W = affine_basis(model, first)[held[first] == 0]
    r = b - A @ q
    delta = np.zeros((n, 3))
    delta[free] = W @ np.linalg.solve(W.T @ A[np.ix_(free, free)] @ W, W.T @ r[free])
    assert np.abs(moved - q - delta).max() < 1e-9 * max(np.abs(delta).max(), 1e-3)
    assert np.abs(delta).max() > 1e-4  # the test moves something
    is_free = held == 0  # the Jacobi point of the moved iterate; held vertices keep theirs
    assert np.abs(moved_hat - (moved + (b - A @ moved) / D[:, None]))[is_free].max() < 1e-9
    assert np.all(moved_hat[~is_free] == q_hat[~is_free])
    assert np.all(moved[n // 2:] == q[n // 2:])  # no held vertex: the second box is left alone

    def objective(x):
        return 0.5 * np.sum(x * (A @ x)) - np.sum(b * x)

    assert objective(moved) < objective(q)
    # no other affine move of the free vertices does better
    for _ in range(5):
        trial = moved.copy()
        trial[free] += W @ (1e-3 * rng.standard_normal((4, 3)))
        assert objective(trial) > objective(moved)


def tall_block_on_ground(coarse: bool, youngs_modulus: float = 1e9):
    rest, tets = box_tets(6, size=(0.3, 1.0, 0.3))
    rest = rest - rest.min(0) + [0.0, 0.01, 0.0]
    builder = frepd.ModelBuilder()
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
