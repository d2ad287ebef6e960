"""Extreme parameters at small size (a 162-tet box, a 128-triangle shell): E = 1e3 … 1e9 Pa,
dt = 1/600 … 1/10 s, inverted and crushed starts, pins pulled apart. No non-finite value ever
reaches a state; a failed step says why; the direct solver keeps stiff objects rigid and the
energy bounded. The models and starts are those of frepd.bench.extremes (the report's grid)."""

import numpy as np
import pytest
from reference import random_rotation, svd_polar

from frepd.bench.extremes import SIZE, box, energy_bounded, mechanical_energy, shell, simulate, spot, volume_ratios

pytestmark = pytest.mark.slow  # the extreme-parameter grid: many full simulations


def checked_run(case, method, dt, steps):
    """simulate() with every state finite and every step's stats consistent."""
    run = simulate(case, method, dt, steps)
    assert run.first_non_finite is None
    assert all((s.reason is not None) >= s.failed and not (s.converged and s.reason) and np.isfinite(s.objective)
               for s in run.stats)
    return run


@pytest.mark.parametrize("start", ["drop", "inverted", "crushed", "pulled"])
@pytest.mark.parametrize("youngs_modulus", [1e3, 1e6, 1e9])
def test_default_solver_stays_finite_above_ground_with_bounded_energy(youngs_modulus, start):
    case = box(youngs_modulus, start)
    for dt in (1 / 600, 1 / 60, 1 / 10):
        run = checked_run(case, "chebyshev", dt, steps=6)
        assert run.state.positions()[:, 1].min() > -1e-4  # and nothing ends inside the ground
        assert energy_bounded(case, run.energies)  # no more than the start stores (pins at their targets)


@pytest.mark.parametrize("dt", [1 / 60, 1 / 10])
def test_stiff_limit_is_a_rigid_motion_with_bounded_energy(dt):
    """E = 1 GPa dropped 5 cm: after 0.6 s it rests undeformed (height ratio 1 ± 1 %, no inverted
    element) and never gained energy."""
    case = box(1e9)
    run = checked_run(case, "direct", dt, steps=round(0.6 / dt))
    p, energies = run.state.positions(), run.energies
    height = (p[:, 1].max() - p[:, 1].min()) / SIZE
    assert height == pytest.approx(1.0, abs=0.01)
    assert np.abs(volume_ratios(case.rest, case.elements, p) - 1.0).max() < 0.01
    assert np.all(np.diff(energies) <= 1e-3 * abs(energies[0]))
    assert p[:, 1].min() == pytest.approx(0.0, abs=1e-4)  # resting on the ground


def test_stiff_spot_lands_rigid_under_the_default_step():
    """The 1 m spot at 1 GPa dropped 5 cm with h = 0.1 s under the default Chebyshev step: it once
    ended at 17 % of its height with 885 inverted tets (the prediction squashed the layer that
    penetrates the ground, which Jacobi-type iterations undo one element ring per iteration).
    Now it lands as a rigid body would: on the ground, at its height, nothing inverted, no
    energy gained, and at rest."""
    case = spot(1e9)
    run = checked_run(case, "chebyshev", 0.1, steps=6)
    p = run.state.positions()
    assert np.ptp(p[:, 1]) / np.ptp(case.rest[:, 1]) == pytest.approx(1.0, abs=0.01)
    assert np.sum(volume_ratios(case.rest, case.elements, p) <= 0) == 0
    assert p[:, 1].min() == pytest.approx(0.0, abs=1e-4)
    assert run.energies.max() <= run.energies[0] + 1e-3 * abs(run.energies[0])
    assert np.abs(run.state.velocities()).max() < 0.01  # m/s


@pytest.mark.parametrize("method", ["direct", "chebyshev"])
def test_crushed_start_recovers_its_shape_with_bounded_energy(method):
    """A 1 MPa box crushed to 1 % of its height springs back (elastically, so it may jump): every
    element regains its volume and orientation, and the mechanical energy never exceeds what the
    crushed state held (gravity + PD strain energy, ½ Σ w ‖G - R‖² <= ½ Σ w here)."""
    case = box(1e6, "crushed")
    run = checked_run(case, method, 1 / 60, steps=40)
    ratios = volume_ratios(case.rest, case.elements, run.state.positions())
    assert ratios.min() > 0.8 and ratios.max() < 1.25
    assert run.energies.max() <= run.energies[0] + 0.5 * case.model.group("strain").weights.sum()


@pytest.mark.parametrize("youngs_modulus", [1e3, 1e9])
def test_shell_with_corners_pulled_apart_stays_finite(youngs_modulus):
    case = shell(youngs_modulus, "pulled")
    for dt in (1 / 600, 1 / 10):
        checked_run(case, "chebyshev", dt, steps=6)


@pytest.mark.parametrize("precision, rise", [("float32", 1e-6), ("float64", 1e-9)])
def test_stiff_thin_shell_keeps_its_energy(precision, rise):
    """A 2 mm shell at 1 GPa: its membrane forces are ~1e4 times its weight. Right-hand sides
    (w p c_j, gathered and then reduced by K q) left rounding of about its weight in float32 and it
    gained energy at every step, unconverged; forces formed per constraint (w (p - A S q) c_j) do
    not. Its free fall under the default step never gains energy and every step converges."""
    case = shell(1e9, "drop", precision=precision)
    run = checked_run(case, "chebyshev", 1 / 600, steps=60)
    assert energy_bounded(case, run.energies)
    assert np.all(np.diff(run.energies) <= rise * abs(run.energies[0]))
    assert all(s.converged for s in run.stats)


def test_the_grids_energies_match_numpy():
    """The helpers the bounds above rest on, against formulas written here (float64): the
    mechanical energy ½ Σ m v² - Σ m g·q of the free particles, the elastic energy a crushed start
    stores (every tet at det G = 0.01, far outside the volume limits [1, 1], so both its strain and
    its volume constraint project to the SVD rotation: ½ Σ (w_strain + w_volume) ‖G - R‖²), and the
    volume ratios."""
    case = box(1e6, "crushed", precision="float64")
    model = case.model
    rng = np.random.default_rng(2)
    v = rng.standard_normal(case.q.shape)
    state = model.state(case.q, v)
    masses, g = model.masses, np.asarray(model.gravity)
    expected = 0.5 * (masses[:, None] * v * v).sum() - (masses * (case.q @ g)).sum()
    assert mechanical_energy(model, state) == pytest.approx(expected, rel=1e-12)

    strain, volume = model.group("strain"), model.group("volume")
    assert np.array_equal(strain.vertices, volume.vertices)
    rest, q = model.internal_rest_positions, case.q[model.vertex_order]
    tets = strain.vertices

    def gradients(x):
        return np.stack([x[tets[:, k]] - x[tets[:, 0]] for k in (1, 2, 3)], axis=2)

    G = gradients(q) @ np.linalg.inv(gradients(rest))
    assert np.allclose(np.linalg.det(G), 0.01)
    stored = 0.5 * ((strain.weights + volume.weights) * ((G - svd_polar(G)) ** 2).sum(axis=(1, 2))).sum()
    assert case.stored_energy_j == pytest.approx(stored, rel=1e-9)
    # the PD weights of an E/ν tet, by hand: 2μV (strain) and 3λV (volume), V = (SIZE/3)³/6
    E, nu = 1e6, 0.3
    mu, lam = E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))
    tet_volume = (SIZE / 3) ** 3 / 6
    assert strain.weights == pytest.approx(np.full(len(tets), 2 * mu * tet_volume), rel=1e-12)
    assert volume.weights == pytest.approx(np.full(len(tets), 3 * lam * tet_volume), rel=1e-12)

    R = random_rotation(rng)
    turned = case.rest @ R.T
    assert volume_ratios(case.rest, case.elements, turned) == pytest.approx(np.ones(len(case.elements)))
    squashed = case.rest * np.array([1.0, 0.5, 2.0])
    assert volume_ratios(case.rest, case.elements, squashed) == pytest.approx(np.ones(len(case.elements)))
    mirrored = case.rest * np.array([-1.0, 1.0, 1.0])
    assert volume_ratios(case.rest, case.elements, mirrored) == pytest.approx(-np.ones(len(case.elements)))
