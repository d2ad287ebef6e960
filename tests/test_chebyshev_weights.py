"""The Chebyshev-accelerated Jacobi step against a float64 numpy re-implementation written from
the method's formulas alone (docs/design.md, "Global step"): SVD polar projections, the Jacobi
point D⁻¹ r of A = M/h² + Σ w SᵀAᵀAS, and Wang's (2015) weights

    ω_k = 1 for the first ``delay`` iterations, ω = 2 / (2 - ρ²) at the next, then ω ← 4 / (4 - ρ² ω),

combined as q⁺ = ω (γ δ + q - q⁻) + q⁻. Unlike a fixed-point test, a wrong weight anywhere in the
sequence (the first one included) moves the iterates and fails here."""

import numpy as np
import pytest
from conftest import box_tets
from reference import svd_polar

import frepd
from frepd.bench.convergence import DT, stretch_and_twist
from frepd.physics.surface_contact import ContactSettings


def chebyshev_weights(rho: float, delay: int, count: int) -> list[float]:
    """ω_1 … ω_count, hand-derived: 1 while fewer than ``delay`` iterations ran, then Wang's recurrence."""
    weights, omega = [], 1.0
    for k in range(count):
        if k < delay:
            omega = 1.0
        elif k == delay:
            omega = 2.0 / (2.0 - rho * rho)
        else:
            omega = 4.0 / (4.0 - rho * rho * omega)
        weights.append(omega)
    return weights


def test_weights_follow_the_closed_form():
    """The recurrence written out by hand for ρ = 0.6, delay 2: 1, 1, 2/1.64, 4/(4 - 0.36·2/1.64), …,
    and its limit 2 / (1 + sqrt(1 - ρ²)) = 2 / 1.8."""
    w = chebyshev_weights(0.6, 2, 60)
    assert w[:2] == [1.0, 1.0]
    assert w[2] == pytest.approx(1.2195121951219512, rel=1e-15)  # 2 / 1.64
    assert w[3] == pytest.approx(4 / (4 - 0.36 * 1.2195121951219512), rel=1e-15)
    assert w[-1] == pytest.approx(2 / 1.8, rel=1e-12)


def box():
    rest, tets = box_tets(2, size=(1.0, 0.6, 0.4))
    builder = frepd.ModelBuilder(gravity=(0, 0, 0))
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest, tets, frepd.Material(stiffness=1e4, density=1000))
    model = builder.finalize("cpu", "float64", vertex_order="none")
    return model, stretch_and_twist(rest, 1.2, 0.5)


def reference_iterates(model, q0: np.ndarray, rho: float, gamma: float, delay: int, count: int) -> np.ndarray:
    """The positions after ``count`` Chebyshev–Jacobi iterations from rest velocity (s = q0), in numpy."""
    (group,) = model.groups  # a raw-stiffness solid: strain constraints only
    verts, coeff, w = group.vertices, group.coefficients, group.weights
    inertia = model.masses / DT**2
    diagonal = inertia.copy()
    np.add.at(diagonal, verts, w[:, None] * (coeff**2).sum(axis=2))

    def jacobi_move(q):
        G = np.einsum("mjd,mje->mde", q[verts], coeff)  # Σ_j x_j c_jᵀ
        pull = (svd_polar(G) - G) * w[:, None, None]
        force = np.zeros_like(q)
        np.add.at(force, verts, np.einsum("mde,mje->mjd", pull, coeff))
        return (force - inertia[:, None] * (q - q0)) / diagonal[:, None]

    q, q_before = q0.copy(), q0.copy()
    for omega in chebyshev_weights(rho, delay, count):
        q, q_before = q + omega * gamma * jacobi_move(q) + (omega - 1) * (q - q_before), q
    return q


@pytest.mark.parametrize("rho, gamma, delay", [(0.6, 0.9, 2), (0.9, 1.0, 0), (0.0, 0.7, 3)])
def test_chebyshev_jacobi_iterates_match_the_formulas(rho, gamma, delay):
    model, deformed = box()
    count = 12
    solver = frepd.PDSolver(model, "chebyshev", iterations=count, rho=rho, gamma=gamma, delay=delay,
                            guard=False, coarse=False, check_every=4)
    out = model.state()
    stats = solver.step(model.state(deformed), out, None, DT)
    assert stats.iterations == count and stats.reason is None
    expected = reference_iterates(model, deformed, rho, gamma, delay, count)
    moved = np.abs(expected - deformed).max()
    assert moved > 1e-3  # the iterations did move the box
    assert np.abs(out.positions() - expected).max() < 1e-9 * moved
