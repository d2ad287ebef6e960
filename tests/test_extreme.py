"""Extreme parameters at small size (a 162-tet box, a 128-triangle shell): E = 1e3 … 1e9 Pa,
dt = 1/600 … 1/10 s, inverted and crushed starts, pins pulled apart. No non-finite value ever
reaches a state; a failed step says why; the direct solver keeps stiff objects rigid and the
energy bounded."""

import numpy as np
import pytest
from conftest import box_tets

import frepd

SIZE = 0.3


def volumes(q, tets):
    a, b, c, d = (q[tets[:, k]] for k in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a)


def box(youngs_modulus, start="drop", pulled=False):
    rest, tets = box_tets(3, size=(SIZE, SIZE, SIZE))
    rest = rest + [0.0, SIZE / 2 + 0.05, 0.0]
    builder = frepd.ModelBuilder()
    builder.add_solid(rest, tets, frepd.Material(youngs_modulus=youngs_modulus, poisson_ratio=0.3, density=1000))
    builder.add_ground(0.0, friction=0.5)
    pins = np.flatnonzero(np.abs(rest[:, 0]) > SIZE / 2 - 1e-6) if pulled else np.zeros(0, int)
    builder.pin(pins)
    model = builder.finalize("cpu", "float32")
    q = rest.copy()
    if start == "inverted":  # mirrored in x: every tetrahedron inside out
        q[:, 0] = -rest[:, 0]
    elif start == "crushed":  # flattened to 1 % of its height
        q[:, 1] = 0.05 + 0.01 * (rest[:, 1] - rest[:, 1].min())
    control = model.control()
    if pulled:
        targets = model.rest_positions.copy()
        targets[pins, 0] *= 3.0
        control.set_pin_targets(targets)
    return model, rest, tets, q, control


def mechanical_energy(model, state):
    q, v = state.positions(), state.velocities()
    return 0.5 * (model.masses[:, None] * v * v).sum() - (model.masses * (q @ model.gravity)).sum()


def simulate(model, q, control, method, dt, steps, iterations=64):
    solver = frepd.PDSolver(model, method, iterations=iterations)
    a, b = model.state(q), model.state()
    energies, all_stats = [mechanical_energy(model, a)], []
    for _ in range(steps):
        stats = solver.step(a, b, control, dt)
        a, b = b, a
        assert np.isfinite(a.q.numpy()).all() and np.isfinite(a.v.numpy()).all()
        assert stats.failed == (stats.reason is not None) and np.isfinite(stats.objective)
        energies.append(mechanical_energy(model, a))
        all_stats.append(stats)
    return a, np.asarray(energies), all_stats


@pytest.mark.parametrize("start", ["drop", "inverted", "crushed", "pulled"])
@pytest.mark.parametrize("youngs_modulus", [1e3, 1e6, 1e9])
def test_default_solver_never_writes_non_finite_values(youngs_modulus, start):
    model, _, _, q, control = box(youngs_modulus, "drop" if start == "pulled" else start, pulled=start == "pulled")
    for dt in (1 / 600, 1 / 60, 1 / 10):
        end, _, _ = simulate(model, q, control, "chebyshev", dt, steps=6)
        assert end.positions()[:, 1].min() > -1e-4  # and nothing ends inside the ground


@pytest.mark.parametrize("dt", [1 / 60, 1 / 10])
def test_stiff_limit_is_a_rigid_motion_with_bounded_energy(dt):
    """E = 1 GPa dropped 5 cm: after 0.6 s it rests undeformed (height ratio 1 ± 1 %, no inverted
    element) and never gained energy."""
    model, rest, tets, q, control = box(1e9)
    end, energies, _ = simulate(model, q, control, "direct", dt, steps=round(0.6 / dt))
    p = end.positions()
    height = (p[:, 1].max() - p[:, 1].min()) / SIZE
    assert height == pytest.approx(1.0, abs=0.01)
    assert np.abs(element_volume_ratios(rest, tets, p) - 1.0).max() < 0.01
    assert np.all(np.diff(energies) <= 1e-3 * abs(energies[0]))
    assert p[:, 1].min() == pytest.approx(0.0, abs=1e-4)  # resting on the ground


def element_volume_ratios(rest, tets, q):
    return volumes(q, tets) / volumes(rest, tets)


@pytest.mark.parametrize("method", ["direct", "chebyshev"])
def test_crushed_start_recovers_its_shape_with_bounded_energy(method):
    """A 1 MPa box crushed to 1 % of its height springs back (elastically, so it may jump): every
    element regains its volume and orientation, and the mechanical energy never exceeds what the
    crushed state held (gravity + PD strain energy, ½ Σ w ‖G - R‖² <= ½ Σ w here)."""
    model, rest, tets, q, control = box(1e6, "crushed")
    end, energies, _ = simulate(model, q, control, method, 1 / 60, steps=40)
    ratios = element_volume_ratios(rest, tets, end.positions())
    assert ratios.min() > 0.8 and ratios.max() < 1.25
    assert energies.max() <= energies[0] + 0.5 * model.group("strain").weights.sum()


@pytest.mark.parametrize("youngs_modulus", [1e3, 1e9])
def test_shell_with_corners_pulled_apart_stays_finite(youngs_modulus):
    n = 8
    xs = np.linspace(0.0, 0.5, n + 1)
    X = np.array([[x, 0.3, z] for z in xs for x in xs])
    idx = lambda i, j: j * (n + 1) + i  # noqa: E731
    F = [f for j in range(n) for i in range(n) for f in ((idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)),
                                                          (idx(i, j), idx(i + 1, j + 1), idx(i, j + 1)))]
    builder = frepd.ModelBuilder()
    builder.add_shell(X, np.array(F), frepd.Material(youngs_modulus=youngs_modulus, thickness=0.002, density=300))
    corners = [idx(0, 0), idx(n, 0)]
    builder.pin(corners)
    builder.add_ground(0.0)
    model = builder.finalize("cpu", "float32")
    control = model.control()
    targets = model.rest_positions.copy()
    targets[corners[1], 0] += 1.0  # twice the width apart
    control.set_pin_targets(targets)
    for dt in (1 / 600, 1 / 10):
        simulate(model, X, control, "chebyshev", dt, steps=6)
