"""The simulated stiffness is the specified one: a cantilever settled under gravity by the
default PDSolver against a linear-elastic P1 FEM static solve of its own (float64, same mesh)."""

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

import frepd
from frepd.physics.surface_contact import ContactSettings
from frepd.scene.objects import box_grid

E, DENSITY, GRAVITY, DT = 1e8, 1000.0, (0.0, -9.81, 0.0), 1 / 200
# heavier damping than the 20/s of the reference case settles in 0.6 s instead of 2 s; the
# fixed point (v = 0, the static equilibrium) does not depend on it
DAMPING, STEPS = 100.0, 120


def bar(cells=(20, 2, 2), size=(1.0, 0.1, 0.1)) -> tuple[np.ndarray, np.ndarray]:
    """A box from the origin to ``size`` (m) of cells[0] × cells[1] × cells[2] cubes, 6 tets each."""
    vertices, tets = box_grid(cells, size)
    return vertices + 0.5 * np.asarray(size), tets


def fem_displacement(vertices, tets, nu: float, pinned, gravity=GRAVITY) -> np.ndarray:
    """Static linear-elastic P1 displacement (N×3, m) under ``gravity`` (m/s²), ``pinned`` vertices
    fixed."""
    mu, lam = E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))
    D = lam * np.outer([1, 1, 1, 0, 0, 0], [1, 1, 1, 0, 0, 0]) + mu * np.diag([2.0, 2, 2, 1, 1, 1])
    n = len(vertices)
    rows, cols, values, load = [], [], [], np.zeros(3 * n)
    for tet in tets:
        A = np.hstack([np.ones((4, 1)), vertices[tet]])
        volume = abs(np.linalg.det(A)) / 6
        grads = np.linalg.inv(A)[1:]  # ∇ of the 4 shape functions (3×4)
        B = np.zeros((6, 12))
        for a, (gx, gy, gz) in enumerate(grads.T):  # Voigt strains xx yy zz, γxy γyz γzx
            B[:, 3 * a:3 * a + 3] = [[gx, 0, 0], [0, gy, 0], [0, 0, gz], [gy, gx, 0], [0, gz, gy], [gz, 0, gx]]
        dofs = (3 * tet[:, None] + np.arange(3)).ravel()
        rows.append(np.repeat(dofs, 12))
        cols.append(np.tile(dofs, 12))
        values.append((volume * B.T @ D @ B).ravel())
        load[dofs] += np.tile(DENSITY * volume / 4 * np.asarray(gravity), 4)
    K = sp.csr_matrix((np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * n, 3 * n))
    free = np.setdiff1d(np.arange(3 * n), (3 * np.asarray(pinned)[:, None] + np.arange(3)).ravel())
    u = np.zeros(3 * n)
    u[free] = spla.spsolve(K[free][:, free].tocsc(), load[free])
    return u.reshape(-1, 3)


def test_fem_reference_is_exact_for_a_hanging_bar():
    # the FEM itself: at ν = 0 a bar hanging along its axis stretches as in 1-D,
    # u(x) = ρ g (2 L x - x²) / (2 E), on average over each cross-section (the tets' nodal loads
    # differ across it); a wrong stiffness or load would miss by its own factor
    vertices, tets = bar()
    pinned = np.flatnonzero(vertices[:, 0] < 1e-9)
    u = fem_displacement(vertices, tets, 0.0, pinned, gravity=(9.81, 0.0, 0.0))
    x = np.unique(vertices[:, 0])[1:]
    stretch = [u[np.isclose(vertices[:, 0], xi), 0].mean() for xi in x]
    np.testing.assert_allclose(stretch, DENSITY * 9.81 * (2 * x - x * x) / (2 * E), rtol=1e-2)


@pytest.mark.parametrize(("nu", "within"), [(0.0, 0.02), (0.3, 0.02), (0.45, 0.02), (0.49, 0.05)])
def test_default_solver_settles_at_the_fem_deflection(nu, within):
    vertices, tets = bar()
    pinned = np.flatnonzero(vertices[:, 0] < 1e-9)
    tip = vertices[:, 0] > 1 - 1e-9
    builder = frepd.ModelBuilder(gravity=GRAVITY, damping=DAMPING)
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(vertices, tets, frepd.Material(youngs_modulus=E, poisson_ratio=nu, density=DENSITY))
    builder.pin(pinned)
    model = builder.finalize("cpu")
    solver = frepd.PDSolver(model)
    a, b = model.state(), model.state()
    tips, stats = [], []
    for _ in range(STEPS):
        stats.append(solver.step(a, b, None, DT))
        a, b = b, a
        tips.append((a.positions() - vertices)[tip, 1].mean())
    reference = fem_displacement(vertices, tets, nu, pinned)[tip, 1].mean()
    assert abs(tips[-1] / reference - 1) < within
    # settled: the mean tip of the last 10 steps is within 0.3 % of the deflection of the 10
    # before (what is left is the float32 floor's step-to-step jitter, ~0.2 % at ν = 0.49)
    assert abs(np.mean(tips[-10:]) - np.mean(tips[-20:-10])) < 3e-3 * abs(reference)
    # a step that stops short of its tolerance says why
    assert all(s.converged or s.reason for s in stats[-20:]) and not any(s.failed for s in stats)
