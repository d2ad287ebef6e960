"""The convergence check of an iterate: the objective ε and the gradient norm ‖∇ε‖ from their
block partials, the histories, the best iterate, the divergence guard and the stop test, all on
the device (docs/design.md, "Convergence test")."""

import warp as wp

from frepd.precision import precision_of, scalar_types
from frepd.solvers.pd.kernels import load

T = scalar_types(__name__)
Real, Vec3 = T.Real, T.Vec3
layout = load("layout", precision_of(__name__))
reductions = load("reductions", precision_of(__name__))

# The guard restarts only when a rise has undone this fraction of the sequence's progress: well
# above the ripple of a healthy Chebyshev sequence.
GUARD_LOST_FRACTION = 0.15
# A check makes progress when the gradient norm falls below this fraction of its value at the
# last progress; PARAM_BACK checks (64 iterations) without progress put a step at its floor.
FLOOR_PROGRESS = 0.9


@wp.func
def record(e: Real, g: Real, sched: wp.array(dtype=Real), energy_history: wp.array(dtype=Real),
           gradient_history: wp.array(dtype=Real)):
    """Append (ε, ‖∇ε‖) to the histories (while they have room) and count the check; returns the
    check's index c (0 for the first iterate)."""
    c = int(sched[layout.SCHED_CHECKS])
    if c < energy_history.shape[0]:
        energy_history[c] = e
        gradient_history[c] = g
    sched[layout.SCHED_CHECKS] = Real(c + 1)
    return c


@wp.func
def track_best(e: Real, g: Real, k: int, c: int, finite: bool, sched: wp.array(dtype=Real)):
    """The first check's start values, the iteration of the first non-finite objective, and the
    best iterate (lowest finite ε; keep_best copies it when SCHED_NEW_BEST is set)."""
    if c == 0:
        sched[layout.SCHED_START_GRADIENT] = g
        sched[layout.SCHED_SEQUENCE_START] = e
        sched[layout.SCHED_SEQUENCE_MIN] = e
    if not finite and sched[layout.SCHED_FIRST_NONFINITE] < Real(0.0):
        sched[layout.SCHED_FIRST_NONFINITE] = Real(k)
    new_best = finite and (sched[layout.SCHED_BEST_ITERATION] < Real(0.0) or e < sched[layout.SCHED_BEST_ENERGY])
    sched[layout.SCHED_NEW_BEST] = Real(0.0)
    if new_best:
        sched[layout.SCHED_NEW_BEST] = Real(1.0)
        sched[layout.SCHED_BEST_ENERGY] = e
        sched[layout.SCHED_BEST_GRADIENT] = g
        sched[layout.SCHED_BEST_ITERATION] = Real(k)


@wp.func
def count_rises(e: Real, c: int, finite: bool, sched: wp.array(dtype=Real)):
    """Consecutive checks at which ε rose, this one included."""
    rises = int(sched[layout.SCHED_RISES])
    if c > 0 and finite:
        if e > sched[layout.SCHED_ENERGY]:
            rises = rises + 1
        else:
            rises = 0
    return rises


@wp.func
def sequence_minimum(e: Real, c: int, finite: bool, sched: wp.array(dtype=Real)):
    """The lowest ε of the current Chebyshev sequence (and its history entry), this check included."""
    lowest = sched[layout.SCHED_SEQUENCE_MIN]
    if finite and e < lowest:
        lowest = e
        sched[layout.SCHED_SEQUENCE_MIN_CHECK] = Real(c)
    sched[layout.SCHED_SEQUENCE_MIN] = lowest
    return lowest


@wp.func
def rose_late(e: Real, lowest: Real, floor: Real, energy_history: wp.array(dtype=Real), first: int,
              low_check: int, back: int):
    """ε (the latest check) is above every objective of the ``back`` checks before the sequence
    minimum (history entry ``low_check``), and above that minimum by more than ``floor`` (J).

    False while the minimum is fewer than ``back`` checks into the sequence (its first history
    entry is ``first``; an early divergence is the lost-progress test's) or beyond the history.
    The peak of those checks, not one value: Chebyshev's ripple decays, so its peaks after the
    minimum stay below the peaks before it while one value may sit in a trough; a divergence
    grows past them."""
    above = False
    if back > 0 and low_check - back >= first and low_check < energy_history.shape[0]:
        peak = energy_history[low_check - back]
        for j in range(low_check - back + 1, low_check):
            peak = wp.max(peak, energy_history[j])
        above = e > peak and e - lowest > floor
    return above


@wp.func
def diverging(e: Real, lowest: Real, rises: int, sched: wp.array(dtype=Real), params: wp.array(dtype=Real),
              energy_history: wp.array(dtype=Real)):
    """Whether the sequence diverges: ε rose at ``window`` checks in a row and undid
    GUARD_LOST_FRACTION of the sequence's progress (beyond the slack), or it rose late
    (:func:`rose_late`, by more than the rise floor of max(|ε_min|, energy scale))."""
    progress = sched[layout.SCHED_SEQUENCE_START] - lowest
    # contact and friction are not variational: near a solution the objective may wander by a
    # little more than Chebyshev's ripple, so a rise must also exceed the slack to count
    scale = wp.max(wp.abs(sched[layout.SCHED_SEQUENCE_START]), params[layout.PARAM_ENERGY_SCALE])
    lost = wp.max(Real(GUARD_LOST_FRACTION) * progress, params[layout.PARAM_SLACK] * scale)
    floor = params[layout.PARAM_RISE_FLOOR] * wp.max(wp.abs(lowest), params[layout.PARAM_ENERGY_SCALE])
    late = rose_late(e, lowest, floor, energy_history, int(sched[layout.SCHED_SEQUENCE_FIRST_CHECK]),
                     int(sched[layout.SCHED_SEQUENCE_MIN_CHECK]), int(params[layout.PARAM_BACK]))
    return (rises >= int(params[layout.PARAM_WINDOW]) and e - lowest > lost) or (rises > 0 and late)


@wp.func
def restart_sequence(c: int, finite: bool, sched: wp.array(dtype=Real)):
    """The guard's restart from the best iterate: ρ ← 1 - 2(1 - ρ) (1 - 4(1 - ρ) after a
    non-finite ε; once ρ is 0, γ halves instead), ω = 1 for ``delay`` iterations, a new sequence
    from the best objective, which it returns."""
    rho = sched[layout.SCHED_RHO]
    if rho > Real(0.0):
        lost = Real(2.0)
        if not finite:
            lost = Real(4.0)
        sched[layout.SCHED_RHO] = wp.max(Real(1.0) - lost * (Real(1.0) - rho), Real(0.0))
    else:
        sched[layout.SCHED_GAMMA] = Real(0.5) * sched[layout.SCHED_GAMMA]
    best = sched[layout.SCHED_BEST_ENERGY]
    sched[layout.SCHED_SINCE_RESTART] = Real(0.0)
    sched[layout.SCHED_SEQUENCE_START] = best
    sched[layout.SCHED_SEQUENCE_MIN] = best
    sched[layout.SCHED_SEQUENCE_FIRST_CHECK] = Real(c + 1)
    sched[layout.SCHED_SEQUENCE_MIN_CHECK] = Real(c)  # the best iterate is not in the new sequence's history
    sched[layout.SCHED_RESTARTS] = sched[layout.SCHED_RESTARTS] + Real(1.0)
    sched[layout.SCHED_RESTART_PENDING] = Real(1.0)
    return best


@wp.func
def track_floor(g: Real, c: int, finite: bool, sched: wp.array(dtype=Real)):
    """Count the checks since ‖∇ε‖ last fell below FLOOR_PROGRESS of its value then (a restart of
    the guard starts the count again): where rounding, not the iteration, sets the gradient, it
    wanders around its floor and the count grows."""
    if c == 0 or sched[layout.SCHED_RESTART_PENDING] != Real(0.0) or (
            finite and g < Real(FLOOR_PROGRESS) * sched[layout.SCHED_FLOOR_GRADIENT]):
        sched[layout.SCHED_FLOOR_GRADIENT] = g
        sched[layout.SCHED_STALLED_CHECKS] = Real(0.0)
    else:
        sched[layout.SCHED_STALLED_CHECKS] = sched[layout.SCHED_STALLED_CHECKS] + Real(1.0)


@wp.func
def stop_test(k: int, g: Real, finite: bool, sched: wp.array(dtype=Real), params: wp.array(dtype=Real),
              running: wp.array(dtype=wp.int32)):
    """Stop the loop at the tolerance or at the iteration limit, not at the floor
    (:func:`track_floor`): past the gradient's floor the slow modes still converge (a stiff
    cantilever's tip, docs/design.md, "Convergence test"). The tolerance is relative to the
    larger of the first gradient and the weight of the object: a resting object starts near its
    solution, and its tiny first gradient is no yardstick."""
    tolerance = params[layout.PARAM_TOLERANCE]
    if tolerance > Real(0.0) and finite and sched[layout.SCHED_RESTART_PENDING] == Real(0.0):
        if g <= tolerance * wp.max(sched[layout.SCHED_START_GRADIENT], params[layout.PARAM_FORCE_SCALE]):
            sched[layout.SCHED_STOPPED] = Real(1.0)
            running[0] = 0
    if Real(k) >= params[layout.PARAM_MAX_ITERATIONS]:
        running[0] = 0


@wp.kernel
def check(
    energy_partials: wp.array(dtype=Real),
    residual_partials: wp.array(dtype=Real),
    params: wp.array(dtype=Real),
    sched: wp.array(dtype=Real),
    energy_history: wp.array(dtype=Real),
    gradient_history: wp.array(dtype=Real),
    running: wp.array(dtype=wp.int32),
):
    """A convergence check of the current iterate q_k: ε(q_k) and ‖∇ε(q_k)‖ from the block
    partials, into the histories; best-iterate bookkeeping; the divergence guard
    (:func:`diverging`, :func:`restart_sequence`: restarts when ε is not finite or diverges,
    gives up and stops the loop after ``max_restarts``); the floor count; the stop test."""
    block, lane = wp.tid()
    e_tile = reductions.total_of(energy_partials)
    r_tile = reductions.total_of(residual_partials)
    if lane != 0:
        return
    e = e_tile[0]
    g = wp.sqrt(r_tile[0])
    k = int(sched[layout.SCHED_ITERATION])
    c = record(e, g, sched, energy_history, gradient_history)
    finite = wp.isfinite(e) and wp.isfinite(g)
    track_best(e, g, k, c, finite, sched)
    rises = count_rises(e, c, finite, sched)
    lowest = sequence_minimum(e, c, finite, sched)
    diverges = diverging(e, lowest, rises, sched, params, energy_history)
    if params[layout.PARAM_GUARD] != Real(0.0) and c > 0 and (diverges or not finite):
        if sched[layout.SCHED_RESTARTS] >= params[layout.PARAM_MAX_RESTARTS]:
            sched[layout.SCHED_GAVE_UP] = Real(1.0)
            running[0] = 0
        else:
            e = restart_sequence(c, finite, sched)
            g = sched[layout.SCHED_GRADIENT]
            rises = 0
    sched[layout.SCHED_RISES] = Real(rises)
    sched[layout.SCHED_ENERGY] = e
    sched[layout.SCHED_GRADIENT] = g
    track_floor(g, c, finite, sched)
    stop_test(k, g, finite, sched, params, running)


@wp.kernel
def keep_best(q: wp.array(dtype=Vec3), sched: wp.array(dtype=Real), best: wp.array(dtype=Vec3)):
    """Copy the current iterate into ``best`` when the latest check found a new lowest objective."""
    i = wp.tid()
    if sched[layout.SCHED_NEW_BEST] != Real(0.0):
        best[i] = q[i]
