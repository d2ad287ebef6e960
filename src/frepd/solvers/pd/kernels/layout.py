"""The step's device-side bookkeeping: the layouts of the per-step schedule/status array
``sched`` and parameter array ``params``, and the per-vertex contact struct. The iteration loop
keeps all its state there, so it needs no host round trip and a step ends with one small read."""

import warp as wp

from frepd.precision import scalar_types

T = scalar_types(__name__)
Real, Vec3 = T.Real, T.Vec3


@wp.struct
class Contacts:
    """Per-vertex contact of the current iterate (the solver's buffers, internal vertex order)."""

    state: wp.array(dtype=wp.int32)  # collider index + 1; 0: free, -1: free again after a contact
    target: wp.array(dtype=Vec3)  # where the collider holds the vertex (m)
    normal: wp.array(dtype=Vec3)  # the collider's outward unit normal there
    force: wp.array(dtype=Vec3)  # the residual at the held vertex: what the collider supplies (N)
    friction: wp.array(dtype=Real)  # the collider's Coulomb coefficient


# Layout of the per-step schedule / status array ``sched``.
SCHED_RHO = wp.constant(0)
SCHED_OMEGA = wp.constant(1)
SCHED_SINCE_RESTART = wp.constant(2)  # iterations since the Chebyshev sequence (re)started
SCHED_RESTARTS = wp.constant(3)
SCHED_GAMMA = wp.constant(4)
SCHED_RISES = wp.constant(5)  # consecutive checks at which the objective rose
SCHED_SEQUENCE_START = wp.constant(6)  # objective when the sequence (re)started
SCHED_SEQUENCE_MIN = wp.constant(7)
SCHED_ITERATION = wp.constant(8)  # iterations done in this step
SCHED_CHECKS = wp.constant(9)  # checks done (entries in the histories)
SCHED_START_GRADIENT = wp.constant(10)
SCHED_ENERGY = wp.constant(11)  # objective at the latest check
SCHED_GRADIENT = wp.constant(12)
SCHED_BEST_ENERGY = wp.constant(13)
SCHED_BEST_ITERATION = wp.constant(14)  # -1: no finite iterate yet
SCHED_NEW_BEST = wp.constant(15)  # the latest check found a new best iterate (keep_best copies it)
SCHED_RESTART_PENDING = wp.constant(16)  # the guard restarts: the next combine returns to the best iterate
SCHED_HOLD = wp.constant(17)  # this iteration's combine returns to the best iterate
SCHED_STOPPED = wp.constant(18)  # the tolerance was reached
SCHED_FELL_BACK = wp.constant(19)  # state_out holds the best iterate, not the last one
SCHED_SANITIZED = wp.constant(20)  # non-finite values were replaced by the start of the step
SCHED_FIRST_NONFINITE = wp.constant(21)  # iteration of the first non-finite objective (-1: none)
SCHED_GAVE_UP = wp.constant(22)  # the guard ran out of restarts
SCHED_BEST_GRADIENT = wp.constant(23)
SCHED_PREDICTION_ENERGY = wp.constant(24)  # objective of the prediction as the first iterate
SCHED_SHIFTED_ENERGY = wp.constant(25)  # objective of the shifted start (see shifted_start)
SCHED_SEQUENCE_FIRST_CHECK = wp.constant(26)  # first history entry of the current Chebyshev sequence
SCHED_SEQUENCE_MIN_CHECK = wp.constant(27)  # history entry of the sequence minimum (before the first: its start)
SCHED_FLOOR_GRADIENT = wp.constant(28)  # gradient norm when it last fell by FLOOR_PROGRESS (see track_floor)
SCHED_STALLED_CHECKS = wp.constant(29)  # checks since then: the step sits at its floor after PARAM_BACK of them
SCHED_SIZE = 30

# Layout of the per-step parameters ``params`` (set from the host before each step).
PARAM_RHO = wp.constant(0)
PARAM_GAMMA = wp.constant(1)
PARAM_TOLERANCE = wp.constant(2)  # stop when ‖∇ε‖ <= tolerance ‖∇ε₀‖ (0: never)
PARAM_MAX_ITERATIONS = wp.constant(3)
PARAM_WINDOW = wp.constant(4)  # guard: rising checks in a row that count as divergence
PARAM_GUARD = wp.constant(5)
PARAM_MAX_RESTARTS = wp.constant(6)
# relative slack of "the objective ended above its best" (and of a rise the lost-progress test
# counts): contact and friction may raise the objective a little (they are not part of it),
# divergence raises it by orders of magnitude
PARAM_SLACK = wp.constant(7)
PARAM_FORCE_SCALE = wp.constant(8)  # ‖(m_i g)‖, N: the tolerance is relative to max(‖∇ε₀‖, this)
# ½ M h² |g|², J (the objective of one step's fall): the slack is relative to max(|ε|, this), so
# rounding noise of a near-zero objective (free fall) is not divergence
PARAM_ENERGY_SCALE = wp.constant(9)
PARAM_BACK = wp.constant(10)  # guard: checks before the sequence minimum that a late rise is compared with;
# also the checks without progress after which a step sits at its floor
# guard: a late rise must also exceed this fraction of max(|ε_min|, energy scale): above float
# rounding without colliders, the slack with them (contact makes the objective wander)
PARAM_RISE_FLOOR = wp.constant(11)
PARAM_SIZE = 12
