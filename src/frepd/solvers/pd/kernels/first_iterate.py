"""The first iterate: the shifted start of objects resting on (or arriving at) a collider, and
the pick between it and the prediction."""

import warp as wp

from frepd.precision import precision_of, scalar_types
from frepd.solvers.pd.kernels import load

T = scalar_types(__name__)
Real, Vec3 = T.Real, T.Vec3
layout = load("layout", precision_of(__name__))


@wp.func
def resting(q_first: Vec3, s: Vec3, n: Vec3, fall: Vec3, resting_gap: Real):
    """Whether a vertex held by the prediction's contact step rests on its collider: its target
    (q_first, a move from the step's start) is less than ``resting_gap`` (m) from its start along
    the normal, and so is its normal motion over the step apart from the fall h²g (s - h²g = h v,
    s the predicted move): not an arrival from above."""
    return wp.abs(wp.dot(q_first, n)) <= resting_gap and wp.abs(wp.dot(s - fall, n)) <= resting_gap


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
    contacts: layout.Contacts,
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
            if resting(q_first[i], s[i], n, fall, resting_gap):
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
    contacts: layout.Contacts,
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
    sinks it by h²g, and the iterations would have to lift the whole body back off its held
    vertices, a slow low-frequency mode. Held vertices move too where the prediction squashed more
    than about an element layer flat onto the collider, which a stiff object's Jacobi-type
    iterations undo only one element ring per iteration. The shifted start is only taken where its
    objective is lower, so soft objects keep the squash. Both candidates depend only on the step's
    input, so a step stays history-free."""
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


@wp.kernel
def pick_start(
    shifted: wp.array(dtype=Vec3),
    sched: wp.array(dtype=Real),
    contacts: layout.Contacts,
    q_first: wp.array(dtype=Vec3),
    q_previous: wp.array(dtype=Vec3),
):
    """First iterate (and its predecessor): the shifted start where its objective is lower than
    the prediction's (a NaN objective never wins). A held vertex the shifted start lifted off its
    collider is free again (state 0: touching later in the step is a fresh contact)."""
    i = wp.tid()
    if sched[layout.SCHED_SHIFTED_ENERGY] < sched[layout.SCHED_PREDICTION_ENERGY]:
        x = shifted[i]
        if contacts.state[i] > 0 and wp.dot(x - contacts.target[i], contacts.normal[i]) > Real(0.0):
            contacts.state[i] = 0
        q_first[i] = x
        q_previous[i] = x
