"""Start of a step: the schedule reset and the inertial prediction."""

import warp as wp

from frepd.precision import precision_of, scalar_types
from frepd.solvers.pd.kernels import load

T = scalar_types(__name__)
Real, Vec3 = T.Real, T.Vec3
layout = load("layout", precision_of(__name__))


@wp.kernel
def reset_schedule(params: wp.array(dtype=Real), sched: wp.array(dtype=Real), running: wp.array(dtype=wp.int32)):
    """Start a step: ρ and γ from params, ω = 1, nothing checked yet, the loop running."""
    for k in range(layout.SCHED_SIZE):
        sched[k] = Real(0.0)
    sched[layout.SCHED_RHO] = params[layout.PARAM_RHO]
    sched[layout.SCHED_GAMMA] = params[layout.PARAM_GAMMA]
    sched[layout.SCHED_OMEGA] = Real(1.0)
    sched[layout.SCHED_BEST_ITERATION] = Real(-1.0)
    sched[layout.SCHED_FIRST_NONFINITE] = Real(-1.0)
    running[0] = 1


@wp.kernel
def predict(
    q: wp.array(dtype=Vec3),
    v: wp.array(dtype=Vec3),
    pinned: wp.array(dtype=wp.int32),
    pin_targets: wp.array(dtype=Vec3),
    gravity: Vec3,
    dt: Real,
    s: wp.array(dtype=Vec3),
    q_first: wp.array(dtype=Vec3),
    q_previous: wp.array(dtype=Vec3),
    contact_state: wp.array(dtype=wp.int32),
):
    """Inertial prediction s = q + h v + h² g, kept as its move from the step's start q (h v + h² g:
    the step solves for the move, docs/design.md, "Precision"), also the first iterate and its
    predecessor (pins at their targets); no vertex touches a collider yet. The contact step then
    resolves it, and the solver may replace it by ``shifted_start``. (Starting free vertices at q + h v instead suits
    an object at rest but not one sliding, whose friction then converges far more slowly in the
    Jacobi-type steps. Seeding the first iterate with the previous step's correction would make a
    step depend on the solver's history: a resumed run would no longer repeat an uninterrupted
    one bitwise.)"""
    i = wp.tid()
    p = v[i] * dt + gravity * (dt * dt)
    if pinned[i] != 0:
        p = pin_targets[i] - q[i]
    s[i] = p
    q_first[i] = p
    q_previous[i] = p
    contact_state[i] = 0
