"""Coulomb friction, the same for every global step: a stiff block on an incline sticks below the
friction angle and slides like a rigid block above it; friction acts relative to the collider."""

import numpy as np
import pytest
from conftest import box_tets

import frepd
from frepd.physics.surface_contact import ContactSettings

MU = 0.3
G = 9.81


def block_on_incline(degrees, mu=MU, precision="float32"):
    """A 0.2 m block (E = 1 MPa) resting on the ground plane; gravity tilted by ``degrees``
    along +x stands for the incline."""
    theta = np.radians(degrees)
    rest, tets = box_tets(2, size=(0.2, 0.2, 0.2))
    rest = rest + [0.0, 0.1, 0.0]
    builder = frepd.ModelBuilder(gravity=(G * np.sin(theta), -G * np.cos(theta), 0.0))
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest, tets, frepd.Material(youngs_modulus=1e6, poisson_ratio=0.3, density=1000))
    builder.add_ground(0.0, friction=mu)
    return builder.finalize("cpu", precision), rest


def slide(method, degrees, steps, dt, iterations):
    model, rest = block_on_incline(degrees)
    solver = frepd.PDSolver(model, method, iterations=iterations)
    a, b = model.state(), model.state()
    for _ in range(steps):
        stats = solver.step(a, b, None, dt)
        assert not stats.failed, stats.reason
        a, b = b, a
    q = a.positions()
    assert q[:, 1].min() > -1e-5  # on the incline, not in it
    return q[:, 0].mean() - rest[:, 0].mean()


def rigid_coulomb(degrees, steps, dt):
    """Slide distance of a rigid block under implicit Euler: a h² N(N+1)/2, a = g(sin θ - μ cos θ)."""
    theta = np.radians(degrees)
    a = max(G * (np.sin(theta) - MU * np.cos(theta)), 0.0)
    return a * dt * dt * steps * (steps + 1) / 2


# (iterations, steps, dt) per method: plain Jacobi needs many iterations for a stiff block (the contact
# impulse reaches it through modes that converge at m/(m + h² K_ii) per iteration; measured at 20°:
# +7.6 % at 64 iterations, +4.5 % at 400); CG runs Warp's solver per iteration and is slow on the CPU
RUNS = {"jacobi": (512, 60, 1 / 60), "chebyshev": (64, 60, 1 / 60), "direct": (32, 60, 1 / 60),
        "direct+chebyshev": (32, 60, 1 / 60), "cg": (16, 20, 1 / 60)}


@pytest.mark.slow
@pytest.mark.parametrize("method", list(RUNS))
def test_block_sticks_below_the_friction_angle(method):
    """tan 10° = 0.18 < μ = 0.3: the block stays (rigid Coulomb: 0; frictionless it would slide
    0.85 m in one second)."""
    iterations, steps, dt = RUNS[method]
    assert abs(slide(method, 10, steps, dt, iterations)) < 5e-3


SLIDES = [(m, d) for m in RUNS for d in (20, 30)]


@pytest.mark.slow
@pytest.mark.parametrize(("method", "degrees"), SLIDES)
def test_block_slides_like_a_rigid_block(method, degrees):
    iterations, steps, dt = RUNS[method]
    expected = rigid_coulomb(degrees, steps, dt)
    assert slide(method, degrees, steps, dt, iterations) == pytest.approx(expected, rel=0.05)


def test_friction_acts_relative_to_a_moving_collider():
    """A block dropped onto a conveyor (ground moving at 0.5 m/s, μ = 1) is carried along: it
    accelerates at μg until it moves with the belt, then sticks."""
    model, _ = block_on_incline(0.0, mu=1.0)
    model.set_collider_pose(0, (0.0, 0.0, 0.0), velocity=(0.5, 0.0, 0.0))
    solver = frepd.PDSolver(model, "direct", iterations=32)
    a, b = model.state(), model.state()
    speeds = []
    for _ in range(30):
        solver.step(a, b, None, 1 / 60)
        a, b = b, a
        speeds.append(a.velocities()[:, 0].mean())
    assert speeds[0] == pytest.approx(G / 60, rel=0.1)  # kinetic: Δv = μ g h in the first step
    assert speeds[-1] == pytest.approx(0.5, rel=0.02)
