"""End of a step: the new positions and velocities from the last or the best iterate."""

import warp as wp

from frepd.precision import precision_of, scalar_types
from frepd.solvers.pd.kernels import load

T = scalar_types(__name__)
Real, Vec3 = T.Real, T.Vec3
layout = load("layout", precision_of(__name__))


@wp.kernel
def finish_step(
    q_start: wp.array(dtype=Vec3),
    q_end: wp.array(dtype=Vec3),
    best: wp.array(dtype=Vec3),
    params: wp.array(dtype=Real),
    sched: wp.array(dtype=Real),
    damping: Real,
    inv_dt: Real,
    q_out: wp.array(dtype=Vec3),
    v_out: wp.array(dtype=Vec3),
):
    """q_{t+1} = q_t + δ and v_{t+1} = δ/h, damped by exp(-damping·h), from the step's move δ.

    q_{t+1} is the last iterate, or the best one of the step when the objective ended non-finite,
    above the best one's by more than the slack (of max(|ε_best|, energy scale)), or while the
    guard was restarting or had given up. Above the best, not only above the start: an iteration
    that ran past its solution (a late divergence, guard off or out of iterations before it
    fired) is far from it long before its objective passes the start's. A non-finite value never
    reaches the state: such a vertex stays at q_t with zero velocity."""
    i = wp.tid()
    e = sched[layout.SCHED_ENERGY]
    best_energy = sched[layout.SCHED_BEST_ENERGY]
    scale = wp.max(wp.abs(best_energy), params[layout.PARAM_ENERGY_SCALE])
    above = e - best_energy > params[layout.PARAM_SLACK] * scale
    restarting = sched[layout.SCHED_RESTART_PENDING] != Real(0.0) or sched[layout.SCHED_GAVE_UP] != Real(0.0)
    fall_back = not wp.isfinite(e) or above or restarting
    have_best = sched[layout.SCHED_BEST_ITERATION] >= Real(0.0)
    move = q_end[i]
    if fall_back and have_best:
        move = best[i]
    x = q_start[i] + move
    v = move * (inv_dt * damping)
    if not (wp.isfinite(x) and wp.isfinite(v)):
        x = q_start[i]
        v = Vec3()
        sched[layout.SCHED_SANITIZED] = Real(1.0)
    q_out[i] = x
    v_out[i] = v
    if i == 0 and fall_back and have_best:
        sched[layout.SCHED_FELL_BACK] = Real(1.0)
