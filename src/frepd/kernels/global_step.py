"""Global step of Projective Dynamics and the per-step bookkeeping around it.

One thread per vertex gathers the forces its adjacent constraints wrote to their slots (vertex
-> slot incidence lists): with the inertia term they are the residual b - A q, so the Jacobi-type
steps never multiply by K (the direct and CG steps' right-hand side also walks the vertex's CSR
row of K); no atomics, so every result is deterministic. The Chebyshev schedule, the convergence checks (block
reductions in a fixed order), the divergence guard, the best-iterate bookkeeping and the stop
test all run on the device and keep their state in one small ``sched`` array: the iteration loop
needs no host round trip (CUDA graphs, ``wp.capture_while``) and a step ends with one small read.
"""

import warp as wp

from frepd.precision import scalar_types

T = scalar_types(__name__)
Real, Vec3, Mat33 = T.Real, T.Vec3, T.Mat33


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
SCHED_SIZE = 28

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
PARAM_BACK = wp.constant(10)  # guard: checks before the sequence minimum that a late rise is compared with
# guard: a late rise must also exceed this fraction of max(|ε_min|, energy scale): above float
# rounding without colliders, the slack with them (contact makes the objective wander)
PARAM_RISE_FLOOR = wp.constant(11)
PARAM_SIZE = 12

# The guard restarts only when a rise has undone this fraction of the sequence's progress:
# Chebyshev's own ripple (measured on spot, standard convergence test) stays below a tenth of it.
GUARD_LOST_FRACTION = 0.15
REDUCTION_BLOCK = 256  # entries per block of the tile reductions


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
    """Inertial prediction s = q + h v + h² g, also the first iterate and its predecessor (pins at
    their targets); no vertex touches a collider yet. The contact step then resolves it, and the
    solver may replace it by ``shifted_start``. (Starting free vertices at q + h v instead suits
    an object at rest but not one sliding: measured on an incline, the Jacobi-type steps'
    friction then converges far more slowly. Seeding the first iterate with the previous step's
    correction makes a step depend on the solver's history, not only on its input state: a
    resumed run would no longer repeat an uninterrupted one bitwise.)"""
    i = wp.tid()
    p = q[i] + v[i] * dt + gravity * (dt * dt)
    if pinned[i] != 0:
        p = pin_targets[i]
    s[i] = p
    q_first[i] = p
    q_previous[i] = p
    contact_state[i] = 0


@wp.func
def resting(q_first: Vec3, s: Vec3, q_start: Vec3, n: Vec3, fall: Vec3, resting_gap: Real):
    """Whether a vertex held by the prediction's contact step rests on its collider: its target is
    less than ``resting_gap`` (m) from its start along the normal, and so is its normal motion over
    the step apart from the fall h²g (s - q_start - h²g = h v): not an arrival from above."""
    return (wp.abs(wp.dot(q_first - q_start, n)) <= resting_gap
            and wp.abs(wp.dot(s - q_start - fall, n)) <= resting_gap)


@wp.func
def longer(a: Vec3, b: Vec3) -> wp.bool:
    """|a| > |b|, ties broken by the components (x, then y, then z): the longest of a set of
    vectors is then the same whatever order they come in (the vertex order is the builder's)."""
    la = wp.dot(a, a)
    lb = wp.dot(b, b)
    if la != lb:
        return la > lb
    if a[0] != b[0]:
        return a[0] > b[0]
    if a[1] != b[1]:
        return a[1] > b[1]
    return a[2] > b[2]


@wp.kernel
def held_shift(
    component_offsets: wp.array(dtype=wp.int32),
    component_vertices: wp.array(dtype=wp.int32),
    s: wp.array(dtype=Vec3),
    q_start: wp.array(dtype=Vec3),
    contacts: Contacts,
    q_first: wp.array(dtype=Vec3),
    fall: Vec3,
    resting_gap: Real,
    shift: wp.array(dtype=Vec3),
    lift: wp.array(dtype=wp.int32),
):
    """shift[c] = the largest contact correction (q_first - s) among the vertices of connected
    component c that rest on a collider, lift[c] = 0. Where none rests but some arrive (an
    impact), shift[c] is the largest normal part of their corrections and lift[c] = 1: the rigid
    lift out of the collider, the stiff limit of an impact. Zero shift if no vertex touches. One
    thread per component; the largest is found independently of the vertex order (:func:`longer`)."""
    c = wp.tid()
    rest = Vec3()
    impact = Vec3()
    for e in range(component_offsets[c], component_offsets[c + 1]):
        i = component_vertices[e]
        if contacts.state[i] > 0:
            n = contacts.normal[i]
            correction = q_first[i] - s[i]
            if resting(q_first[i], s[i], q_start[i], n, fall, resting_gap):
                if longer(correction, rest):
                    rest = correction
            else:
                normal_part = n * wp.dot(correction, n)
                if longer(normal_part, impact):
                    impact = normal_part
    lifted = 0
    if wp.dot(rest, rest) == Real(0.0) and wp.dot(impact, impact) > Real(0.0):
        rest = impact
        lifted = 1
    shift[c] = rest
    lift[c] = lifted


@wp.kernel
def shifted_start(
    s: wp.array(dtype=Vec3),
    pinned: wp.array(dtype=wp.int32),
    contacts: Contacts,
    vertex_component: wp.array(dtype=wp.int32),
    shift: wp.array(dtype=Vec3),
    lift: wp.array(dtype=wp.int32),
    squash_depth: Real,
    q_first: wp.array(dtype=Vec3),
    shifted: wp.array(dtype=Vec3),
):
    """The other candidate first iterate: each free vertex at its prediction moved by its
    component's ``held_shift``, pinned ones at their targets, held ones where the prediction's
    contact step put them, unless the shift lifts them off their collider (``pick_start`` then
    frees them): in a lifted component (an impact), and elsewhere where it would lift them by more
than ``squash_depth`` (m).

    An object resting (or sliding) on a collider then starts next to its solution: the prediction
    sinks it by h²g and the iterations would have to lift the whole body back off its held
    vertices, a slow low-frequency mode. Held vertices move too where the prediction squashed more
    than about an element layer flat onto the collider, which a stiff object's Jacobi-type
    iterations undo one element ring per iteration (measured: spot at 1 GPa dropped at h = 0.1 s
    ended at 17 % of its height with 885 inverted tets); freeing the shallow ones as well left a
    1 GPa spot at h = 1/60 s balanced on a vertex or two, rising step after step. The shifted start
    is only taken where its objective is lower, so soft objects keep the squash. Both candidates
    depend only on the step's input, so a step stays history-free."""
    i = wp.tid()
    x = q_first[i]
    if pinned[i] == 0:
        c = vertex_component[i]
        moved = s[i] + shift[c]
        if contacts.state[i] <= 0:
            x = moved
        else:
            squash = wp.dot(moved - contacts.target[i], contacts.normal[i])
            if squash > squash_depth or (lift[c] != 0 and squash > Real(0.0)):
                x = moved
    shifted[i] = x


@wp.func
def friction_point(x: Vec3, r: Vec3, n: Vec3, k: Real, mu: Real, x_start: Vec3, collider_velocity: Vec3, dt: Real):
    """Where a vertex held on a collider at x (normal n) goes next: the Jacobi point of its
    tangential residual, y = x + r_t / k (k = m/h² + K_ii), projected onto the friction disc.
    With D the tangential displacement of y relative to the collider over the step and λ = -r·n
    the normal force, it sticks (D removed) when k|D| <= μλ and keeps D (1 - μλ / (k|D|))
    otherwise (kinetic friction). Its fixed points are Coulomb's: r_t = -friction force,
    |r_t| <= μλ, equal when sliding. A vertex the collider no longer pushes (λ <= 0) stays at x
    (the contact step releases it)."""
    normal_force = -wp.dot(r, n)
    if normal_force <= Real(0.0):
        return x
    y = x + (r + n * normal_force) / k
    relative = y - x_start - collider_velocity * dt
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
    contacts: Contacts,
    collider_velocities: wp.array(dtype=Vec3),
    inc_offsets: wp.array(dtype=wp.int32),
    inc_slot: wp.array(dtype=wp.int32),
    slots: wp.array(dtype=Vec3),
    diagonal: wp.array(dtype=Real),
    correction: wp.array(dtype=Vec3),
    increment: wp.array(dtype=Vec3),
    vertex_energy: wp.array(dtype=Real),
    residual_sq: wp.array(dtype=Real),
):
    """r = b - A q for vertex i (r = -∇ε, N: the inertia term plus the gathered forces), the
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
    pulls away from the collider)."""
    i = wp.tid()
    if pinned[i] != 0:
        correction[i] = pin_targets[i] - q[i]
        increment[i] = correction[i]
        vertex_energy[i] = Real(0.0)
        residual_sq[i] = Real(0.0)
        return
    m = mass[i] * inv_dt2
    qi = q[i]
    d = qi - s[i]
    force = Vec3()
    for e in range(inc_offsets[i], inc_offsets[i + 1]):
        force = force + slots[inc_slot[e]]
    r = force - d * m
    vertex_energy[i] = Real(0.5) * m * wp.dot(d, d)
    rr = wp.dot(r, r)
    if contacts.state[i] > 0:
        n = contacts.normal[i]
        target = friction_point(contacts.target[i], r, n, m + diagonal[i], contacts.friction[i], q_start[i],
                                collider_velocities[contacts.state[i] - 1], dt)
        correction[i] = target - qi
        increment[i] = correction[i]
        contacts.force[i] = r
        rn = wp.dot(r, n)
        if rn < Real(0.0):
            excess = wp.max(wp.length(r - n * rn) + contacts.friction[i] * rn, Real(0.0))
            rr = excess * excess
    else:
        increment[i] = r / (m + diagonal[i])
        correction[i] = r
    residual_sq[i] = rr


@wp.func
def step_scale(sched: wp.array(dtype=Real), relax: int):
    """The factor of the step's increment in the combine: γ for a relaxed step, 1 otherwise."""
    if relax != 0:
        return sched[SCHED_GAMMA]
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
    if sched[SCHED_HOLD] != Real(0.0):
        x = best[i]
        q[i] = x
        q_previous[i] = x
        return
    # as q + (ω γ δ + (ω - 1)(q - q⁻)): the small move summed first (q - q⁻ of two near positions is
    # exact) and added to q once, so a float32 iterate carries one rounding of its coordinates
    omega = sched[SCHED_OMEGA]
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
def reset_schedule(params: wp.array(dtype=Real), sched: wp.array(dtype=Real), running: wp.array(dtype=wp.int32)):
    """Start a step: ρ and γ from params, ω = 1, nothing checked yet, the loop running."""
    for k in range(SCHED_SIZE):
        sched[k] = Real(0.0)
    sched[SCHED_RHO] = params[PARAM_RHO]
    sched[SCHED_GAMMA] = params[PARAM_GAMMA]
    sched[SCHED_OMEGA] = Real(1.0)
    sched[SCHED_BEST_ITERATION] = Real(-1.0)
    sched[SCHED_FIRST_NONFINITE] = Real(-1.0)
    running[0] = 1


@wp.kernel
def chebyshev_schedule(delay: int, chebyshev: int, sched: wp.array(dtype=Real)):
    """ω for the next iterate (Wang 2015): 1 for ``delay`` iterations after a (re)start, then the
    Chebyshev recurrence; counts the iteration and arms a pending return to the best iterate."""
    rho = sched[SCHED_RHO]
    omega = sched[SCHED_OMEGA]
    since = int(sched[SCHED_SINCE_RESTART])
    sched[SCHED_HOLD] = sched[SCHED_RESTART_PENDING]
    sched[SCHED_RESTART_PENDING] = Real(0.0)
    if chebyshev == 0 or since < delay:
        omega = Real(1.0)
    elif since == delay:
        omega = Real(2.0) / (Real(2.0) - rho * rho)
    else:
        omega = Real(4.0) / (Real(4.0) - rho * rho * omega)
    sched[SCHED_OMEGA] = omega
    sched[SCHED_SINCE_RESTART] = Real(since + 1)
    sched[SCHED_ITERATION] = sched[SCHED_ITERATION] + Real(1.0)


@wp.kernel
def block_sums(values: wp.array(dtype=Real), out_offset: int, out: wp.array(dtype=Real)):
    """out[offset + b] = sum of block b of ``values`` (REDUCTION_BLOCK entries, zero-padded),
    summed by a tile reduction: a fixed order, so the result is deterministic."""
    b, lane = wp.tid()
    tile = wp.tile_load(values, shape=REDUCTION_BLOCK, offset=b * REDUCTION_BLOCK)
    wp.tile_store(out, wp.tile_sum(tile), offset=out_offset + b)


@wp.kernel
def block_sums_pair(
    a: wp.array(dtype=Real), b_values: wp.array(dtype=Real), a_offset: int,
    a_out: wp.array(dtype=Real), b_out: wp.array(dtype=Real),
):
    """block_sums of two arrays of the same length in one launch."""
    b, lane = wp.tid()
    ta = wp.tile_load(a, shape=REDUCTION_BLOCK, offset=b * REDUCTION_BLOCK)
    tb = wp.tile_load(b_values, shape=REDUCTION_BLOCK, offset=b * REDUCTION_BLOCK)
    wp.tile_store(a_out, wp.tile_sum(ta), offset=a_offset + b)
    wp.tile_store(b_out, wp.tile_sum(tb), offset=b)


@wp.func
def total_of(partials: wp.array(dtype=Real)):
    """Sum of all block partials, block by block in a fixed order (a 1-entry tile)."""
    acc = wp.tile_zeros(shape=1, dtype=Real)
    blocks = (partials.shape[0] + REDUCTION_BLOCK - 1) // REDUCTION_BLOCK
    for c in range(blocks):
        acc += wp.tile_sum(wp.tile_load(partials, shape=REDUCTION_BLOCK, offset=c * REDUCTION_BLOCK))
    return acc


@wp.kernel
def energy_total(energy_partials: wp.array(dtype=Real), slot: int, sched: wp.array(dtype=Real)):
    """sched[slot] = the objective from its block partials (fixed order, as in ``check``)."""
    block, lane = wp.tid()
    e_tile = total_of(energy_partials)
    if lane == 0:
        sched[slot] = e_tile[0]


@wp.kernel
def pick_start(
    shifted: wp.array(dtype=Vec3),
    sched: wp.array(dtype=Real),
    contacts: Contacts,
    q_first: wp.array(dtype=Vec3),
    q_previous: wp.array(dtype=Vec3),
):
    """First iterate (and its predecessor): the shifted start where its objective is lower than
    the prediction's (a NaN objective never wins). A held vertex the shifted start lifted off its
    collider is free again (state 0: touching later in the step is a fresh contact)."""
    i = wp.tid()
    if sched[SCHED_SHIFTED_ENERGY] < sched[SCHED_PREDICTION_ENERGY]:
        x = shifted[i]
        if contacts.state[i] > 0 and wp.dot(x - contacts.target[i], contacts.normal[i]) > Real(0.0):
            contacts.state[i] = 0
        q_first[i] = x
        q_previous[i] = x


@wp.func
def rose_late(e: Real, lowest: Real, floor: Real, energy_history: wp.array(dtype=Real), first: int,
              low_check: int, back: int):
    """ε (the latest check) is above every objective of the ``back`` checks before the sequence
    minimum (history entry ``low_check``), and above that minimum by more than ``floor`` (J).

    False while the minimum is fewer than ``back`` checks into the sequence (its first history
    entry is ``first``; an early divergence is the lost-progress test's) or beyond the history.
    Why the peak of those checks and not one value: Chebyshev's ripple decays, so its peaks after
    the minimum stay below the peaks before it while one value may sit in a trough (spot,
    s = 1e6, automatic ρ for 1536 iterations, a check every 16: a ripple peak 1.5e-4 of ε above the
    minimum passes the check 64 iterations before it, never their peak); a divergence grows past
    them."""
    above = False
    if back > 0 and low_check - back >= first and low_check < energy_history.shape[0]:
        peak = energy_history[low_check - back]
        for j in range(low_check - back + 1, low_check):
            peak = wp.max(peak, energy_history[j])
        above = e > peak and e - lowest > floor
    return above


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
    partials, into the histories; best-iterate bookkeeping; the divergence guard; the stop test.

    Guard: the sequence restarts from the best iterate (ω = 1 for ``delay`` iterations) with
    ρ ← 1 - 2(1 - ρ) (1 - 4(1 - ρ) after a non-finite ε; once ρ is 0, γ halves instead) when ε is
    not finite, or when
    * it rose at ``window`` checks in a row and undid GUARD_LOST_FRACTION of the sequence's
      progress (beyond the slack): an early divergence;
    * or it rose at this check above every value of the ``back`` checks that led to the sequence
      minimum, by more than ``rise_floor`` · max(|ε_min|, energy scale) (see :func:`rose_late`):
      a late one. Near the solution the progress is large, and a rise to 15 % of it is orders of
      magnitude above the converged objective (spot, E = 1e5, ρ = 0.99978, float32, measured
      with session 4's combine: best check at iteration 320, 0.06 J above ε*; the lost-progress
      test fires at 584, 635 J above it, this one at 352). No ``window`` here: the peak of those
      checks already stands above the ripple, and a late divergence is erratic (checked every
      iteration, it did not rise 12 times in a row above that peak before iteration 825; this
      test fires at 340).
    After ``max_restarts`` restarts the guard gives up and the loop stops."""
    block, lane = wp.tid()
    e_tile = total_of(energy_partials)
    r_tile = total_of(residual_partials)
    if lane != 0:
        return
    e = e_tile[0]
    g = wp.sqrt(r_tile[0])
    k = int(sched[SCHED_ITERATION])
    c = int(sched[SCHED_CHECKS])
    if c < energy_history.shape[0]:
        energy_history[c] = e
        gradient_history[c] = g
    sched[SCHED_CHECKS] = Real(c + 1)
    finite = wp.isfinite(e) and wp.isfinite(g)
    if c == 0:
        sched[SCHED_START_GRADIENT] = g
        sched[SCHED_SEQUENCE_START] = e
        sched[SCHED_SEQUENCE_MIN] = e
    if not finite and sched[SCHED_FIRST_NONFINITE] < Real(0.0):
        sched[SCHED_FIRST_NONFINITE] = Real(k)
    new_best = finite and (sched[SCHED_BEST_ITERATION] < Real(0.0) or e < sched[SCHED_BEST_ENERGY])
    sched[SCHED_NEW_BEST] = Real(0.0)
    if new_best:
        sched[SCHED_NEW_BEST] = Real(1.0)
        sched[SCHED_BEST_ENERGY] = e
        sched[SCHED_BEST_GRADIENT] = g
        sched[SCHED_BEST_ITERATION] = Real(k)
    rises = int(sched[SCHED_RISES])
    if c > 0 and finite:
        if e > sched[SCHED_ENERGY]:
            rises = rises + 1
        else:
            rises = 0
    lowest = sched[SCHED_SEQUENCE_MIN]
    if finite and e < lowest:
        lowest = e
        sched[SCHED_SEQUENCE_MIN_CHECK] = Real(c)
    sched[SCHED_SEQUENCE_MIN] = lowest
    progress = sched[SCHED_SEQUENCE_START] - lowest
    # contact and friction are not variational: near a solution the objective may wander by a
    # little more than Chebyshev's ripple, so a rise must also exceed the slack to count
    scale = wp.max(wp.abs(sched[SCHED_SEQUENCE_START]), params[PARAM_ENERGY_SCALE])
    lost = wp.max(Real(GUARD_LOST_FRACTION) * progress, params[PARAM_SLACK] * scale)
    floor = params[PARAM_RISE_FLOOR] * wp.max(wp.abs(lowest), params[PARAM_ENERGY_SCALE])
    late = rose_late(e, lowest, floor, energy_history, int(sched[SCHED_SEQUENCE_FIRST_CHECK]),
                     int(sched[SCHED_SEQUENCE_MIN_CHECK]), int(params[PARAM_BACK]))
    diverging = (rises >= int(params[PARAM_WINDOW]) and e - lowest > lost) or (rises > 0 and late)
    if params[PARAM_GUARD] != Real(0.0) and c > 0 and (diverging or not finite):
        if sched[SCHED_RESTARTS] >= params[PARAM_MAX_RESTARTS]:
            sched[SCHED_GAVE_UP] = Real(1.0)
            running[0] = 0
        else:
            rho = sched[SCHED_RHO]
            if rho > Real(0.0):
                lost = Real(2.0)
                if not finite:
                    lost = Real(4.0)
                sched[SCHED_RHO] = wp.max(Real(1.0) - lost * (Real(1.0) - rho), Real(0.0))
            else:
                sched[SCHED_GAMMA] = Real(0.5) * sched[SCHED_GAMMA]
            best = sched[SCHED_BEST_ENERGY]
            sched[SCHED_SINCE_RESTART] = Real(0.0)
            sched[SCHED_SEQUENCE_START] = best
            sched[SCHED_SEQUENCE_MIN] = best
            sched[SCHED_SEQUENCE_FIRST_CHECK] = Real(c + 1)
            sched[SCHED_SEQUENCE_MIN_CHECK] = Real(c)  # the best iterate is not in the new sequence's history
            sched[SCHED_RESTARTS] = sched[SCHED_RESTARTS] + Real(1.0)
            sched[SCHED_RESTART_PENDING] = Real(1.0)
            rises = 0
            e = best
            g = sched[SCHED_GRADIENT]
    sched[SCHED_RISES] = Real(rises)
    sched[SCHED_ENERGY] = e
    sched[SCHED_GRADIENT] = g
    # the stop test is relative to the larger of the first gradient and the weight of the object:
    # a resting object starts near its solution, and its tiny first gradient is no yardstick
    tolerance = params[PARAM_TOLERANCE]
    if tolerance > Real(0.0) and finite and sched[SCHED_RESTART_PENDING] == Real(0.0):
        if g <= tolerance * wp.max(sched[SCHED_START_GRADIENT], params[PARAM_FORCE_SCALE]):
            sched[SCHED_STOPPED] = Real(1.0)
            running[0] = 0
    if Real(k) >= params[PARAM_MAX_ITERATIONS]:
        running[0] = 0


@wp.kernel
def keep_best(q: wp.array(dtype=Vec3), sched: wp.array(dtype=Real), best: wp.array(dtype=Vec3)):
    """Copy the current iterate into ``best`` when the latest check found a new lowest objective."""
    i = wp.tid()
    if sched[SCHED_NEW_BEST] != Real(0.0):
        best[i] = q[i]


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
    """q_{t+1} and v_{t+1} = (q_{t+1} - q_t)/h, damped by exp(-damping·h).

    q_{t+1} is the last iterate, or the best one of the step when the objective ended non-finite,
    above the best one's by more than the slack (of max(|ε_best|, energy scale)), or while the
    guard was restarting or had given up. Above the best, not only above the start: an iteration
    that ran past its solution (a late divergence, guard off or out of iterations before it
    fired) is far from it long before its objective passes the start's. A non-finite value never
    reaches the state: such a vertex stays at q_t with zero velocity."""
    i = wp.tid()
    e = sched[SCHED_ENERGY]
    best_energy = sched[SCHED_BEST_ENERGY]
    above = e - best_energy > params[PARAM_SLACK] * wp.max(wp.abs(best_energy), params[PARAM_ENERGY_SCALE])
    restarting = sched[SCHED_RESTART_PENDING] != Real(0.0) or sched[SCHED_GAVE_UP] != Real(0.0)
    fall_back = not wp.isfinite(e) or above or restarting
    have_best = sched[SCHED_BEST_ITERATION] >= Real(0.0)
    x = q_end[i]
    if fall_back and have_best:
        x = best[i]
    v = (x - q_start[i]) * (inv_dt * damping)
    if not (wp.isfinite(x) and wp.isfinite(v)):
        x = q_start[i]
        v = Vec3()
        sched[SCHED_SANITIZED] = Real(1.0)
    q_out[i] = x
    v_out[i] = v
    if i == 0 and fall_back and have_best:
        sched[SCHED_FELL_BACK] = Real(1.0)


@wp.kernel
def copy_vec3(src: wp.array(dtype=Vec3), dst: wp.array(dtype=Vec3)):
    i = wp.tid()
    dst[i] = src[i]
