"""Anderson acceleration AA(m) of the local/global fixed-point map (Peng et al. 2018).

With G the plain iteration and F(x) = G(x) - x, the accelerated iterate is x⁺ = G(x_k) - ΔG θ,
θ = argmin ‖F_k - ΔF θ‖, ΔF / ΔG the differences of the last m residuals / map values (a ring of
m columns). Everything runs on the device with no host round trip: one thread per vertex forms
the new difference column and its products with the others, deterministic tile reductions in a
fixed order give the new row of the Gram matrix ΔFᵀΔF and the right side ΔFᵀF_k, and one thread
solves the m×m normal equations (Jacobi-scaled, regularised, Cholesky; θ = 0 when they are not
positive definite or θ is not finite). Held vertices (pinned, or held by contact) are not mixed:
they stay where the plain map put them, and their residual does not enter the least squares.
G is the plain map of the global step, without Chebyshev's momentum: on the Chebyshev steps AA
mixes the relaxed Jacobi (or direct) iterates in place of the Chebyshev weights: both accelerate
the same map, and stacked they gain little over Chebyshev alone (docs/design.md, "Anderson
acceleration").

The per-step status lives in the small ``state`` array (layout below); the energy-decrease
safeguard (``accept``) sets ``redo`` when the accelerated iterate's objective is not below the
last accepted one, and the solver then takes the plain iterate instead (``wp.capture_if``). The
comparison sums the per-element changes of the objective's terms against a copy of the accepted
iterate's terms, not the two totals: near convergence a Jacobi-type iteration lowers the
objective by less than the rounding of a float32 total; the sum of small changes resolves it.
"""

import warp as wp

from frepd.precision import precision_of, scalar_types
from frepd.solvers.pd.kernels import load

T = scalar_types(__name__)
combine = load("combine", precision_of(__name__))
reductions = load("reductions", precision_of(__name__))
Real, Vec3 = T.Real, T.Vec3

# Layout of the per-step status array ``state``.
STATE_COLUMNS = wp.constant(0)  # difference columns in the ring (0..m)
STATE_NEXT = wp.constant(1)  # ring slot the next column goes to
STATE_HAVE_PREVIOUS = wp.constant(2)  # F, the move and x of the previous iterate are stored
STATE_ENERGY_CHANGE = wp.constant(3)  # objective of this iteration's iterate - the accepted one's
STATE_MIXED = wp.constant(4)  # this iteration's iterate is accelerated (θ may be nonzero)
STATE_REJECTIONS = wp.constant(5)  # accelerated iterates the safeguard replaced, this step
STATE_ACCEPTANCES = wp.constant(6)  # accelerated iterates accepted, this step
STATE_SIZE = 7


@wp.kernel
def start(state: wp.array(dtype=Real)):
    """Start a step: empty history, nothing counted (the solver then keeps the first iterate's terms)."""
    for k in range(STATE_SIZE):
        state[k] = Real(0.0)


@wp.kernel
def energy_change(
    constraint_energy: wp.array(dtype=Real),
    vertex_energy: wp.array(dtype=Real),
    accepted_constraint: wp.array(dtype=Real),
    accepted_vertex: wp.array(dtype=Real),
    constraint_stride: int,
    change: wp.array(dtype=Real),
):
    """change[i] = term i of the objective at the latest evaluation minus its value at the
    accepted iterate: the constraint terms at 0 … constraint_stride (padded), the vertex
    (inertia) terms after them; zero in the padding."""
    i = wp.tid()
    d = Real(0.0)
    if i < constraint_stride:
        if i < constraint_energy.shape[0]:
            d = constraint_energy[i] - accepted_constraint[i]
    else:
        j = i - constraint_stride
        if j < vertex_energy.shape[0]:
            d = vertex_energy[j] - accepted_vertex[j]
    change[i] = d


@wp.kernel
def keep_energies(
    constraint_energy: wp.array(dtype=Real),
    vertex_energy: wp.array(dtype=Real),
    redo: wp.array(dtype=wp.int32),
    always: int,
    constraint_stride: int,
    accepted_constraint: wp.array(dtype=Real),
    accepted_vertex: wp.array(dtype=Real),
):
    """The latest evaluation's objective terms become the accepted iterate's (``always``, or
    when the safeguard kept the accelerated iterate: redo[0] = 0). Same layout as energy_change."""
    i = wp.tid()
    if always == 0 and redo[0] != 0:
        return
    if i < constraint_stride:
        if i < constraint_energy.shape[0]:
            accepted_constraint[i] = constraint_energy[i]
    else:
        j = i - constraint_stride
        if j < vertex_energy.shape[0]:
            accepted_vertex[j] = vertex_energy[j]


@wp.func
def history_continues(state: wp.array(dtype=Real), hold: bool):
    """Whether the new values extend the stored history: a previous value is stored and this is
    no return to the best iterate."""
    return state[STATE_HAVE_PREVIOUS] != Real(0.0) and not hold


@wp.kernel
def differences(
    x: wp.array(dtype=Vec3),
    g_x: wp.array(dtype=Vec3),
    increment: wp.array(dtype=Vec3),
    pinned: wp.array(dtype=wp.int32),
    contact_state: wp.array(dtype=wp.int32),
    sched: wp.array(dtype=Real),
    hold_slot: int,
    relax: int,
    state: wp.array(dtype=Real),
    window: int,
    stride: int,
    f_previous: wp.array(dtype=Vec3),
    move_previous: wp.array(dtype=Vec3),
    x_previous: wp.array(dtype=Vec3),
    g_plain: wp.array(dtype=Vec3),
    df: wp.array2d(dtype=Vec3),
    dg: wp.array2d(dtype=Vec3),
    products: wp.array(dtype=Real),
):
    """Vertex i of the new difference column ΔF = F_k - F_{k-1}, ΔG = ΔX + ΔF and its
    contributions products[j·stride + i] = ΔF_new·ΔF_j and products[(m + j)·stride + i] = ΔF_j·F_k
    for the columns j in use (zero elsewhere and for the padding i >= n). F_k = G(x_k) - x_k is
    the step's move, read from the global step's increment (γ δ̂, or the direct and CG steps' δ)
    rather than formed as the difference of two stored positions: in float32 that difference of
    1 m coordinates carries ~1e-7 m of rounding, as much as the move itself near convergence, and
    the least squares would fit noise. ΔG is formed from the same small pieces, ΔX = x_k - x_{k-1}
    of two near positions being exact, and ``mix`` adds the correction to x_k once: G_k - ΔG θ of
    stored positions would carry their rounding times |θ| (large where the columns are nearly
    dependent) into every iterate. F is zero at held vertices (pinned, or held
    by contact) in the least squares; ΔG takes their actual move G(x) - x there, so a vertex
    released later in the window mixes with its true map differences. G(x_k) is kept in
    ``g_plain`` for the safeguard. The new values become the stored previous ones, except in an
    iteration the divergence guard sent back to the best iterate (sched[hold_slot] != 0): that
    one is no map value, and the history starts over after it."""
    i = wp.tid()
    n = g_x.shape[0]
    hold = sched[hold_slot] != Real(0.0)
    have = history_continues(state, hold)
    col = int(state[STATE_NEXT])
    columns = 0
    if have:
        columns = wp.min(int(state[STATE_COLUMNS]) + 1, window)
    f = Vec3()
    if i < n:
        move = g_x[i] - x[i]  # held: wherever the pin or the contact put it
        if pinned[i] == 0 and contact_state[i] <= 0:
            move = increment[i] * combine.step_scale(sched, relax)
            f = move
        if have:
            df[col, i] = f - f_previous[i]
            dg[col, i] = x[i] - x_previous[i] + (move - move_previous[i])
        if not hold:
            f_previous[i] = f
            move_previous[i] = move
            x_previous[i] = x[i]
        g_plain[i] = g_x[i]
    for j in range(window):
        gram = Real(0.0)
        right = Real(0.0)
        if i < n and j < columns:
            gram = wp.dot(df[col, i], df[j, i])
            right = wp.dot(df[j, i], f)
        products[j * stride + i] = gram
        products[(window + j) * stride + i] = right


@wp.func
def push_column(sums: wp.array(dtype=Real), window: int, hold: bool, state: wp.array(dtype=Real),
                gram: wp.array(dtype=Real)):
    """Write the new column's Gram row (sums[0:m]) into the Gram matrix ΔFᵀΔF (m×m, row-major) and
    advance the ring (the history restarts after a return to the best iterate); returns the
    columns in use."""
    have = history_continues(state, hold)
    columns = 0
    if have:
        col = int(state[STATE_NEXT])
        columns = wp.min(int(state[STATE_COLUMNS]) + 1, window)
        for j in range(columns):
            gram[col * window + j] = sums[j]
            gram[j * window + col] = sums[j]
        state[STATE_NEXT] = Real((col + 1) % window)
    else:
        state[STATE_NEXT] = Real(0.0)
    state[STATE_COLUMNS] = Real(columns)
    state[STATE_HAVE_PREVIOUS] = Real(0.0)
    if not hold:
        state[STATE_HAVE_PREVIOUS] = Real(1.0)
    return columns


@wp.func
def factorize(columns: int, window: int, regularization: Real, sums: wp.array(dtype=Real),
              gram: wp.array(dtype=Real), factor: wp.array(dtype=Real)):
    """The scales s_j = 1/‖ΔF_j‖ (over the consumed Gram row in sums[0:m]) and the Cholesky factor
    L (lower, row-major) of the scaled, regularised Gram matrix S ΔFᵀΔF S + regularization·I;
    False when a pivot is not positive."""
    ok = columns > 0
    for j in range(columns):
        d = gram[j * window + j]
        if d > Real(0.0):
            sums[j] = Real(1.0) / wp.sqrt(d)
        else:
            ok = False
    for j in range(columns):
        if ok:
            s = Real(1.0) + regularization
            for k in range(j):
                s -= factor[j * window + k] * factor[j * window + k]
            if s > Real(0.0) and wp.isfinite(s):
                pivot = wp.sqrt(s)
                factor[j * window + j] = pivot
                for i in range(j + 1, columns):
                    t = gram[i * window + j] * sums[i] * sums[j]
                    for k in range(j):
                        t -= factor[i * window + k] * factor[j * window + k]
                    factor[i * window + j] = t / pivot
            else:
                ok = False
    return ok


@wp.func
def substitute(columns: int, window: int, sums: wp.array(dtype=Real), factor: wp.array(dtype=Real),
               theta: wp.array(dtype=Real)):
    """θ = S z from forward (L y = S ΔFᵀF) and back (Lᵀ z = y) substitution; False when θ is not
    finite."""
    for j in range(columns):
        t = sums[window + j] * sums[j]
        for k in range(j):
            t -= factor[j * window + k] * theta[k]
        theta[j] = t / factor[j * window + j]
    for jj in range(columns):
        j = columns - 1 - jj
        t = theta[j]
        for k in range(j + 1, columns):
            t -= factor[k * window + j] * theta[k]
        theta[j] = t / factor[j * window + j]
    ok = bool(True)
    for j in range(columns):
        theta[j] = theta[j] * sums[j]
        if not wp.isfinite(theta[j]):
            ok = False
    return ok


@wp.kernel
def solve(
    partials: wp.array(dtype=Real),
    column_stride: int,
    window: int,
    sched: wp.array(dtype=Real),
    hold_slot: int,
    regularization: Real,
    state: wp.array(dtype=Real),
    sums: wp.array(dtype=Real),
    gram: wp.array(dtype=Real),
    factor: wp.array(dtype=Real),
    theta: wp.array(dtype=Real),
):
    """Sum the block partials of the 2m products (fixed order), update the Gram matrix ΔFᵀΔF
    with the new column, and solve for θ: with s_j = 1/‖ΔF_j‖ the scaled normal equations
    (S ΔFᵀΔF S + regularization·I) S⁻¹θ = S ΔFᵀF_k by Cholesky (one thread). θ = 0 and the
    iterate stays plain when a pivot is not positive or θ is not finite. Advances the ring."""
    block, lane = wp.tid()
    for c in range(2 * window):
        acc = reductions.sum_of_blocks(partials, c * column_stride, column_stride // reductions.REDUCTION_BLOCK)
        if lane == 0:
            sums[c] = acc[0]
    if lane != 0:
        return
    columns = push_column(sums, window, sched[hold_slot] != Real(0.0), state, gram)
    factored = factorize(columns, window, regularization, sums, gram, factor)
    finite = substitute(columns, window, sums, factor, theta)
    ok = factored and finite
    state[STATE_MIXED] = Real(0.0)
    if ok:
        state[STATE_MIXED] = Real(1.0)
    else:
        for j in range(window):
            theta[j] = Real(0.0)


@wp.kernel
def mix(
    x: wp.array(dtype=Vec3),
    f: wp.array(dtype=Vec3),
    pinned: wp.array(dtype=wp.int32),
    contact_state: wp.array(dtype=wp.int32),
    state: wp.array(dtype=Real),
    dg: wp.array2d(dtype=Vec3),
    theta: wp.array(dtype=Real),
    q: wp.array(dtype=Vec3),
):
    """The accelerated iterate q = G_k - ΔG θ = x_k + (F_k - ΔG θ) at the free vertices (held ones
    keep G_k), the small correction summed first and added to x_k once."""
    i = wp.tid()
    if state[STATE_MIXED] == Real(0.0) or pinned[i] != 0 or contact_state[i] > 0:
        return
    move = f[i]
    for j in range(int(state[STATE_COLUMNS])):
        move = move - dg[j, i] * theta[j]
    q[i] = x[i] + move


@wp.kernel
def accept(partials: wp.array(dtype=Real), state: wp.array(dtype=Real), redo: wp.array(dtype=wp.int32)):
    """Peng's energy-decrease safeguard: the objective change of an accelerated iterate against
    the accepted one, summed from the block partials of ``energy_change`` (fixed order); if it is
    not negative (or not finite) the iterate is replaced by the plain one (redo = 1; the solver
    evaluates it and keeps its terms) and the history restarts from it."""
    block, lane = wp.tid()
    acc = reductions.sum_of_blocks(partials, 0, partials.shape[0] // reductions.REDUCTION_BLOCK)
    if lane != 0:
        return
    change = acc[0]
    state[STATE_ENERGY_CHANGE] = change
    again = 0
    if state[STATE_MIXED] != Real(0.0):
        if change < Real(0.0):
            state[STATE_ACCEPTANCES] = state[STATE_ACCEPTANCES] + Real(1.0)
        else:
            again = 1
            state[STATE_REJECTIONS] = state[STATE_REJECTIONS] + Real(1.0)
            state[STATE_COLUMNS] = Real(0.0)
            state[STATE_NEXT] = Real(0.0)
    redo[0] = again
