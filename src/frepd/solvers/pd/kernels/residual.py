"""The residual r = b - A q with friction at held vertices, the Jacobi increment and the
right-hand side of the reduced global steps. One thread per vertex gathers the forces its
adjacent constraints wrote to their slots (vertex -> slot incidence lists): no product with K,
no atomics, so every result is deterministic."""

import warp as wp

from frepd.precision import precision_of, scalar_types
from frepd.solvers.pd.kernels import load

T = scalar_types(__name__)
Real, Vec3 = T.Real, T.Vec3
layout = load("layout", precision_of(__name__))


@wp.func
def friction_point(x: Vec3, r: Vec3, n: Vec3, k: Real, mu: Real, collider_velocity: Vec3, dt: Real):
    """Where a vertex held on a collider at x (normal n) goes next: the Jacobi point of its
    tangential residual, y = x + r_t / k (k = m/h² + K_ii), projected onto the friction disc.
    With D the tangential displacement of y relative to the collider over the step and λ = -r·n
    the normal force, it sticks (D removed) when k|D| <= μλ and keeps D (1 - μλ / (k|D|))
    otherwise (kinetic friction); x and y are moves from the step's start. Its fixed points are
    Coulomb's: r_t = -friction force, |r_t| <= μλ, equal when sliding. A vertex the collider no
    longer pushes (λ <= 0) stays at x (the contact step releases it)."""
    normal_force = -wp.dot(r, n)
    if normal_force <= Real(0.0):
        return x
    y = x + (r + n * normal_force) / k
    relative = y - collider_velocity * dt
    slip = relative - n * wp.dot(relative, n)
    length = wp.length(slip)
    hold = mu * normal_force / k
    if length <= hold:
        return y - slip
    return y - slip * (hold / length)


@wp.kernel
def residual(
    q: wp.array(dtype=Vec3),
    s: wp.array(dtype=Vec3),
    q_start: wp.array(dtype=Vec3),
    mass: wp.array(dtype=Real),
    inv_dt2: Real,
    dt: Real,
    pinned: wp.array(dtype=wp.int32),
    pin_targets: wp.array(dtype=Vec3),
    contacts: layout.Contacts,
    collider_velocities: wp.array(dtype=Vec3),
    inc_offsets: wp.array(dtype=wp.int32),
    inc_slot: wp.array(dtype=wp.int32),
    slots: wp.array(dtype=Vec3),
    diagonal: wp.array(dtype=Real),
    surface_force: wp.array(dtype=Vec3),
    surface_weight: wp.array(dtype=Real),
    surface_energy: wp.array(dtype=Real),
    correction: wp.array(dtype=Vec3),
    increment: wp.array(dtype=Vec3),
    vertex_energy: wp.array(dtype=Real),
    residual_sq: wp.array(dtype=Real),
):
    """r = b - A q for vertex i (r = -∇ε, N: the inertia term plus the gathered forces; q, s and the
    contact targets are moves from the step's start q_start, so q - s is a difference of small
    moves, docs/design.md, "Precision"), the
    Jacobi increment δ̂ = D⁻¹ r (the move to the Jacobi point q + δ̂, kept as a move: formed from
    r it is exact to its own rounding, where q̂ - q of two stored positions is not), and the
    right-hand side of the direct and CG steps in correction form: A_ff δ_f = r_f, with
    δ_h = target - q on the held rows (pinned, or held by contact), so that q + δ solves
    A_ff x_f = b_f - A_fh q_h; it needs no product with K, and r is small where b and A q are
    large (a stiff body in float32). Pinned vertices stay at their targets.

    At a vertex held by contact, r is the force the collider must supply (``contacts.force``); its
    Jacobi point (and its target in the reduced right-hand side, which the direct and CG steps keep)
    is ``friction_point`` (δ̂ the move to it), so every global step moves it the same way and the combine
    accelerates that move like any other (Chebyshev included). Its normal part pushing into the
    collider is balanced, and friction balances the tangential part up to μ times that: only the
    tangential excess over the friction cone counts into the gradient norm (all of r once it
    pulls away from the collider).

    Contact between surfaces adds its forces, weights (to the Jacobi diagonal) and energies
    (``surface_*``: surface_forces.surface_forces; zeros without it)."""
    i = wp.tid()
    if pinned[i] != 0:
        correction[i] = (pin_targets[i] - q_start[i]) - q[i]
        increment[i] = correction[i]
        vertex_energy[i] = Real(0.0)
        residual_sq[i] = Real(0.0)
        return
    m = mass[i] * inv_dt2
    qi = q[i]
    d = qi - s[i]
    force = surface_force[i]
    for e in range(inc_offsets[i], inc_offsets[i + 1]):
        force = force + slots[inc_slot[e]]
    r = force - d * m
    vertex_energy[i] = Real(0.5) * m * wp.dot(d, d) + surface_energy[i]
    k = m + diagonal[i] + surface_weight[i]
    rr = wp.dot(r, r)
    if contacts.state[i] > 0:
        n = contacts.normal[i]
        target = friction_point(contacts.target[i], r, n, k, contacts.friction[i],
                                collider_velocities[contacts.state[i] - 1], dt)
        correction[i] = target - qi
        increment[i] = correction[i]
        contacts.force[i] = r
        rn = wp.dot(r, n)
        if rn < Real(0.0):
            excess = wp.max(wp.length(r - n * rn) + contacts.friction[i] * rn, Real(0.0))
            rr = excess * excess
    else:
        increment[i] = r / k
        correction[i] = r
    residual_sq[i] = rr
