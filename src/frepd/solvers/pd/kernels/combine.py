"""The Chebyshev weights and the combine that forms the next iterate; iterate buffer copies."""

import warp as wp

from frepd.precision import precision_of, scalar_types
from frepd.solvers.pd.kernels import load

T = scalar_types(__name__)
Real, Vec3 = T.Real, T.Vec3
layout = load("layout", precision_of(__name__))


@wp.kernel
def chebyshev_schedule(delay: int, chebyshev: int, sched: wp.array(dtype=Real)):
    """ω for the next iterate (Wang 2015): 1 for ``delay`` iterations after a (re)start, then the
    Chebyshev recurrence; counts the iteration and arms a pending return to the best iterate."""
    rho = sched[layout.SCHED_RHO]
    omega = sched[layout.SCHED_OMEGA]
    since = int(sched[layout.SCHED_SINCE_RESTART])
    sched[layout.SCHED_HOLD] = sched[layout.SCHED_RESTART_PENDING]
    sched[layout.SCHED_RESTART_PENDING] = Real(0.0)
    if chebyshev == 0 or since < delay:
        omega = Real(1.0)
    elif since == delay:
        omega = Real(2.0) / (Real(2.0) - rho * rho)
    else:
        omega = Real(4.0) / (Real(4.0) - rho * rho * omega)
    sched[layout.SCHED_OMEGA] = omega
    sched[layout.SCHED_SINCE_RESTART] = Real(since + 1)
    sched[layout.SCHED_ITERATION] = sched[layout.SCHED_ITERATION] + Real(1.0)


@wp.func
def step_scale(sched: wp.array(dtype=Real), relax: int):
    """The factor of the step's increment in the combine: γ for a relaxed step, 1 otherwise."""
    if relax != 0:
        return sched[layout.SCHED_GAMMA]
    return Real(1.0)


@wp.func
def combine_vertex(
    i: int,
    q_previous: wp.array(dtype=Vec3),
    q: wp.array(dtype=Vec3),
    increment: wp.array(dtype=Vec3),
    best: wp.array(dtype=Vec3),
    sched: wp.array(dtype=Real),
    relax: int,
):
    """:func:`combine` for vertex i (also fused with the contact: contact.combine_and_resolve)."""
    if sched[layout.SCHED_HOLD] != Real(0.0):
        x = best[i]
        q[i] = x
        q_previous[i] = x
        return
    # as q + (ω γ δ + (ω - 1)(q - q⁻)): the small move summed first (q - q⁻ of two near positions is
    # exact) and added to q once, so a float32 iterate carries one rounding of its coordinates
    omega = sched[layout.SCHED_OMEGA]
    qi = q[i]
    q_previous[i] = qi + (step_scale(sched, relax) * increment[i] * omega + (qi - q_previous[i]) * (omega - Real(1.0)))


@wp.kernel
def combine(
    q_previous: wp.array(dtype=Vec3),
    q: wp.array(dtype=Vec3),
    increment: wp.array(dtype=Vec3),
    best: wp.array(dtype=Vec3),
    sched: wp.array(dtype=Real),
    relax: int,
):
    """Chebyshev step q⁺ = ω(γ δ + q - q⁻) + q⁻, evaluated as q + (ωγδ + (ω - 1)(q - q⁻)) (δ: the
    step's increment q̂ - q; ω = 1: relaxed step; relax = 0: γ = 1), written over q⁻ (each thread
    reads its own entries first). After a guard restart both q and q⁺ return to the best iterate
    of the step instead."""
    combine_vertex(wp.tid(), q_previous, q, increment, best, sched, relax)


@wp.kernel
def swap(a: wp.array(dtype=Vec3), b: wp.array(dtype=Vec3)):
    """Exchange two iterate buffers (keeps a captured loop body's buffer roles fixed)."""
    i = wp.tid()
    x = a[i]
    a[i] = b[i]
    b[i] = x


@wp.kernel
def copy_vec3(src: wp.array(dtype=Vec3), dst: wp.array(dtype=Vec3)):
    """dst[i] = src[i] for every vertex (a copy that a captured graph can replay)."""
    i = wp.tid()
    dst[i] = src[i]
