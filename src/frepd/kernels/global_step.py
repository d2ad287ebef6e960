"""Global step of Projective Dynamics and the per-step bookkeeping around it.

One thread per vertex gathers the right-hand-side contributions its adjacent constraints
wrote to their slots (vertex -> slot incidence lists) and its CSR row of the constant matrix; no atomics, so every
result is deterministic. The Chebyshev schedule and its divergence guard run on the device
(one thread), which keeps the whole K-iteration loop free of host round trips (CUDA graphs).
"""

import warp as wp

from frepd.precision import scalar_types

T = scalar_types(__name__)
Real, Vec3, Mat33 = T.Real, T.Vec3, T.Mat33

# Layout of the per-step schedule array.
SCHED_RHO = wp.constant(0)
SCHED_OMEGA = wp.constant(1)
SCHED_SINCE_RESTART = wp.constant(2)
SCHED_RESTARTS = wp.constant(3)
SCHED_GAMMA = wp.constant(4)
SCHED_RISES = wp.constant(5)
SCHED_START_ENERGY = wp.constant(6)
SCHED_MIN_ENERGY = wp.constant(7)
SCHED_SIZE = 8
# The guard restarts only when a rise has undone this fraction of the sequence's progress:
# Chebyshev's own ripple (measured on spot, DESIGN §5 case) stays below a tenth of it.
GUARD_LOST_FRACTION = 0.15


@wp.kernel
def predict(
    q: wp.array(dtype=Vec3),
    v: wp.array(dtype=Vec3),
    pinned: wp.array(dtype=wp.int32),
    pin_targets: wp.array(dtype=Vec3),
    gravity: Vec3,
    dt: Real,
    s: wp.array(dtype=Vec3),
    q_start: wp.array(dtype=Vec3),
    contact_state: wp.array(dtype=wp.int32),
):
    """Inertial prediction s = q + h v + h² g, also the first iterate (pins at their targets);
    no vertex is held by contact yet."""
    i = wp.tid()
    p = q[i] + v[i] * dt + gravity * (dt * dt)
    if pinned[i] != 0:
        p = pin_targets[i]
    s[i] = p
    q_start[i] = p
    contact_state[i] = 0


@wp.kernel
def residual(
    q: wp.array(dtype=Vec3),
    s: wp.array(dtype=Vec3),
    mass: wp.array(dtype=Real),
    inv_dt2: Real,
    pinned: wp.array(dtype=wp.int32),
    pin_targets: wp.array(dtype=Vec3),
    contact_state: wp.array(dtype=wp.int32),
    contact_target: wp.array(dtype=Vec3),
    contact_free: wp.array(dtype=Vec3),
    inc_offsets: wp.array(dtype=wp.int32),
    inc_slot: wp.array(dtype=wp.int32),
    slots: wp.array(dtype=Vec3),
    row_offsets: wp.array(dtype=wp.int32),
    columns: wp.array(dtype=wp.int32),
    values: wp.array(dtype=Real),
    diagonal: wp.array(dtype=Real),
    reduced: int,
    rhs_reduced: wp.array(dtype=Vec3),
    jacobi: wp.array(dtype=Vec3),
    vertex_energy: wp.array(dtype=Real),
    residual_sq: wp.array(dtype=Real),
):
    """r = b - A q for vertex i (r = -∇ε), the Jacobi point q + D⁻¹ r, and (if ``reduced``,
    for the direct and CG steps) the right-hand side b_f - A_fp q_p of the system with the
    pinned vertices eliminated. Pinned vertices, and vertices held by contact, stay at their
    targets."""
    i = wp.tid()
    if pinned[i] != 0:
        rhs_reduced[i] = pin_targets[i]
        jacobi[i] = pin_targets[i]
        vertex_energy[i] = Real(0.0)
        residual_sq[i] = Real(0.0)
        return
    m = mass[i] * inv_dt2
    b = s[i] * m
    for e in range(inc_offsets[i], inc_offsets[i + 1]):
        b = b + slots[inc_slot[e]]
    qi = q[i]
    aq = qi * m
    coupling = Vec3()
    for e in range(row_offsets[i], row_offsets[i + 1]):
        j = columns[e]
        kq = q[j] * values[e]
        aq = aq + kq
        if reduced != 0:
            if pinned[j] != 0:
                coupling = coupling + kq
    r = b - aq
    if reduced != 0:
        rhs_reduced[i] = b - coupling
    d = qi - s[i]
    vertex_energy[i] = Real(0.5) * m * wp.dot(d, d)
    free_point = qi + r / (m + diagonal[i])
    if contact_state[i] != 0:
        # held by contact: stays put; the contact step reads the free point to release it
        contact_free[i] = free_point
        free_point = contact_target[i]
        # the contact force balances the normal part of r; only its tangential part counts
        residual_sq[i] = Real(0.0)
    else:
        residual_sq[i] = wp.dot(r, r)
    jacobi[i] = free_point


@wp.kernel
def combine(
    q_prev: wp.array(dtype=Vec3),
    q: wp.array(dtype=Vec3),
    q_hat: wp.array(dtype=Vec3),
    sched: wp.array(dtype=Real),
    relax: int,
    q_next: wp.array(dtype=Vec3),
):
    """Chebyshev step q⁺ = ω(γ(q̂ - q) + q - q⁻) + q⁻ (ω = 1: relaxed step; relax = 0: γ = 1)."""
    i = wp.tid()
    omega = sched[SCHED_OMEGA]
    gamma = Real(1.0)
    if relax != 0:
        gamma = sched[SCHED_GAMMA]
    qp = q_prev[i]
    qi = q[i]
    q_next[i] = (gamma * (q_hat[i] - qi) + qi - qp) * omega + qp


@wp.kernel
def reset_schedule(params: wp.array(dtype=Real), sched: wp.array(dtype=Real)):
    """Start a step: ρ and γ from params = [ρ, γ], ω = 1, no restarts."""
    sched[SCHED_RHO] = params[0]
    sched[SCHED_GAMMA] = params[1]
    sched[SCHED_OMEGA] = Real(1.0)
    sched[SCHED_SINCE_RESTART] = Real(0.0)
    sched[SCHED_RESTARTS] = Real(0.0)
    sched[SCHED_RISES] = Real(0.0)


@wp.kernel
def chebyshev_schedule(
    k: int,
    delay: int,
    window: int,
    guard: int,
    chebyshev: int,
    energy: wp.array(dtype=Real),
    sched: wp.array(dtype=Real),
):
    """ω for iterate k+1 (Wang 2015). Guard: when ε(q_k) is not finite, or has risen in each of
    the last `window` iterations and so undone GUARD_LOST_FRACTION of the progress since the
    sequence began (divergence, not Chebyshev's ripple), restart the sequence (ω = 1 for
    `delay` iterations) with ρ ← 1 - 2(1 - ρ)."""
    rho = sched[SCHED_RHO]
    omega = sched[SCHED_OMEGA]
    since = int(sched[SCHED_SINCE_RESTART])
    rises = int(sched[SCHED_RISES])
    now = energy[k]
    if since == 0:
        sched[SCHED_START_ENERGY] = now
        sched[SCHED_MIN_ENERGY] = now
    if k > 0:
        if now > energy[k - 1]:
            rises = rises + 1
        else:
            rises = 0
    lowest = wp.min(sched[SCHED_MIN_ENERGY], now)
    sched[SCHED_MIN_ENERGY] = lowest
    progress = sched[SCHED_START_ENERGY] - lowest
    diverging = rises >= window and now - lowest > Real(GUARD_LOST_FRACTION) * progress
    if guard != 0 and (diverging or not wp.isfinite(now)):
        rho = wp.max(Real(1.0) - Real(2.0) * (Real(1.0) - rho), Real(0.0))
        since = 0
        rises = 0
        sched[SCHED_START_ENERGY] = now
        sched[SCHED_MIN_ENERGY] = now
        sched[SCHED_RESTARTS] = sched[SCHED_RESTARTS] + Real(1.0)
    if chebyshev == 0 or since < delay:
        omega = Real(1.0)
    elif since == delay:
        omega = Real(2.0) / (Real(2.0) - rho * rho)
    else:
        omega = Real(4.0) / (Real(4.0) - rho * rho * omega)
    sched[SCHED_RHO] = rho
    sched[SCHED_OMEGA] = omega
    sched[SCHED_SINCE_RESTART] = Real(since + 1)
    sched[SCHED_RISES] = Real(rises)


@wp.kernel
def partial_sums(
    values: wp.array(dtype=Real), count: int, chunk: int, out_offset: int, out: wp.array(dtype=Real)
):
    """Deterministic reduction, first level: out[offset + c] = sum of values[c*chunk : (c+1)*chunk]."""
    c = wp.tid()
    total = Real(0.0)
    for i in range(c * chunk, wp.min((c + 1) * chunk, count)):
        total = total + values[i]
    out[out_offset + c] = total


@wp.kernel
def partial_sums_pair(
    a: wp.array(dtype=Real), b: wp.array(dtype=Real), count: int, chunk: int, a_offset: int,
    a_out: wp.array(dtype=Real), b_out: wp.array(dtype=Real),
):
    """partial_sums of two arrays of the same length in one pass."""
    c = wp.tid()
    sa = Real(0.0)
    sb = Real(0.0)
    for i in range(c * chunk, wp.min((c + 1) * chunk, count)):
        sa = sa + a[i]
        sb = sb + b[i]
    a_out[a_offset + c] = sa
    b_out[c] = sb


@wp.kernel
def record_totals(
    energy_partials: wp.array(dtype=Real),
    residual_partials: wp.array(dtype=Real),
    k: int,
    energy_history: wp.array(dtype=Real),
    gradient_history: wp.array(dtype=Real),
):
    """Second level: ε(q_k) and ‖∇ε(q_k)‖ into the per-iteration histories."""
    e = Real(0.0)
    for i in range(energy_partials.shape[0]):
        e = e + energy_partials[i]
    r = Real(0.0)
    for i in range(residual_partials.shape[0]):
        r = r + residual_partials[i]
    energy_history[k] = e
    gradient_history[k] = wp.sqrt(r)


@wp.kernel
def finish_step(
    q_start: wp.array(dtype=Vec3),
    q_end: wp.array(dtype=Vec3),
    damping: Real,
    inv_dt: Real,
    q_out: wp.array(dtype=Vec3),
    v_out: wp.array(dtype=Vec3),
):
    """q_{t+1} and v_{t+1} = (q_{t+1} - q_t)/h, damped by exp(-damping·h)."""
    i = wp.tid()
    x = q_end[i]
    v_out[i] = (x - q_start[i]) * (inv_dt * damping)
    q_out[i] = x


@wp.kernel
def copy_vec3(src: wp.array(dtype=Vec3), dst: wp.array(dtype=Vec3)):
    i = wp.tid()
    dst[i] = src[i]


@wp.kernel
def gather_free(src: wp.array(dtype=Vec3), free: wp.array(dtype=wp.int32), dst: wp.array(dtype=Vec3)):
    i = wp.tid()
    dst[i] = src[free[i]]


@wp.kernel
def scatter_free(src: wp.array(dtype=Vec3), free: wp.array(dtype=wp.int32), dst: wp.array(dtype=Vec3)):
    i = wp.tid()
    dst[free[i]] = src[i]
