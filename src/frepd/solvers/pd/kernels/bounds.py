"""The displacement bounds of contact between surfaces (docs/design.md, "Contact between bodies"):
set at each detection from the pairs' slacks, per surface vertex on its motion beyond its body's
mean motion and per body on that mean motion, and the clamp of an iterate to them."""

import warp as wp

from frepd.physics.surface_contact import BOUND_FRACTION
from frepd.precision import precision_of, scalar_types
from frepd.solvers.pd.kernels import load

T = scalar_types(__name__)
Real, Vec3 = T.Real, T.Vec3
proximity = load("proximity", precision_of(__name__))
Surface, Pairs, UNBOUNDED = proximity.Surface, proximity.Pairs, proximity.UNBOUNDED


@wp.kernel
def set_bounds(q: wp.array(dtype=Vec3), surface: Surface, pairs: Pairs, full: int):
    """Each surface vertex's bound (m): BOUND_FRACTION of the smallest slack of the pairs it is in
    (as a vertex, a triangle corner or an edge end), on its motion from its position now (the
    anchor) beyond its body's mean motion; and the smallest slack of its pairs with other bodies.
    ``full``: after a detection (not a refresh), which also sets the origin of the refreshes."""
    s = wp.tid()
    slack = pairs.vertex_slack[s]
    cross = pairs.vertex_cross[s]
    for k in range(surface.vertex_triangle_offsets[s], surface.vertex_triangle_offsets[s + 1]):
        slack = wp.min(slack, pairs.triangle_slack[surface.vertex_triangles[k]])
        cross = wp.min(cross, pairs.triangle_cross[surface.vertex_triangles[k]])
    for k in range(surface.vertex_edge_offsets[s], surface.vertex_edge_offsets[s + 1]):
        slack = wp.min(slack, pairs.edge_slack[surface.vertex_edges[k]])
        cross = wp.min(cross, pairs.edge_cross[surface.vertex_edges[k]])
    pairs.bound[s] = Real(BOUND_FRACTION) * wp.max(slack, Real(0.0))
    pairs.cross[s] = cross
    pairs.anchor[s] = q[surface.vertex[s]]
    if full != 0:
        pairs.origin[s] = q[surface.vertex[s]]
    if s == 0:
        pairs.bound_hit[0] = 0
        if full != 0:
            pairs.moved_max[0] = Real(0.0)
            pairs.stale[0] = 0
        pairs.detections[1 - full] = pairs.detections[1 - full] + 1


@wp.kernel
def body_boxes(q: wp.array(dtype=Vec3), surface: Surface, pairs: Pairs):
    """The box of every body's surface vertices at iterate q (one thread per body)."""
    b = wp.tid()
    lower = Vec3(Real(UNBOUNDED), Real(UNBOUNDED), Real(UNBOUNDED))
    upper = -lower
    for k in range(surface.body_vertex_offsets[b], surface.body_vertex_offsets[b + 1]):
        x = proximity.at(surface, q, surface.vertex[surface.body_vertices[k]])
        lower = wp.min(lower, x)
        upper = wp.max(upper, x)
    pairs.body_lower[b] = lower
    pairs.body_upper[b] = upper


@wp.func
def box_distance(lower_a: Vec3, upper_a: Vec3, lower_b: Vec3, upper_b: Vec3):
    """Distance (m) between two axis-aligned boxes (0 when they overlap)."""
    zero = Vec3()
    return wp.length(wp.max(zero, wp.max(lower_b - upper_a, lower_a - upper_b)))


@wp.func
def has_other_contact(surface: Surface, b: int):
    """Whether body b has a contact surface and touches other bodies."""
    return surface.body_other[b] != 0 and surface.body_vertex_offsets[b + 1] > surface.body_vertex_offsets[b]


@wp.kernel
def set_body_bounds(surface: Surface, pairs: Pairs, largest_gap: Real):
    """Each body's bound (m) on its mean motion: BOUND_FRACTION of the smallest slack of its pairs
    with other bodies, counting a body whose box is farther than the query distance at its box
    distance (less the largest gap); unbounded with no other body it could touch."""
    b = wp.tid()
    nearest = Real(UNBOUNDED)
    if has_other_contact(surface, b):
        for c in range(surface.body_self.shape[0]):
            if c != b and has_other_contact(surface, c):
                d = box_distance(pairs.body_lower[b], pairs.body_upper[b], pairs.body_lower[c], pairs.body_upper[c])
                # pairs beyond the query distance at the detection, less what both sides moved since
                far = surface.query - Real(2.0) * pairs.moved_max[0]
                nearest = wp.min(nearest, wp.max(d, far) - largest_gap)
        for k in range(surface.body_vertex_offsets[b], surface.body_vertex_offsets[b + 1]):
            nearest = wp.min(nearest, pairs.cross[surface.body_vertices[k]])
    pairs.body_bound[b] = Real(BOUND_FRACTION) * wp.max(nearest, Real(0.0))


@wp.kernel
def body_motion(q: wp.array(dtype=Vec3), surface: Surface, pairs: Pairs):
    """The mean motion of every body's surface vertices from their anchors in iterate q, and that
    motion shortened to the body's bound (one thread per body)."""
    b = wp.tid()
    start = surface.body_vertex_offsets[b]
    count = surface.body_vertex_offsets[b + 1] - start
    shift = Vec3()
    for k in range(start, start + count):
        s = surface.body_vertices[k]
        shift = shift + (q[surface.vertex[s]] - pairs.anchor[s])
    if count > 0:
        shift = shift / Real(count)
    pairs.body_shift[b] = shift
    length = wp.length(shift)
    bound = pairs.body_bound[b]
    if length > bound:
        pairs.body_move[b] = shift * (bound / length)
        pairs.bound_hit[0] = 1
    else:
        pairs.body_move[b] = shift


@wp.kernel
def clamp_to_bounds(q: wp.array(dtype=Vec3), pinned: wp.array(dtype=wp.int32), surface: Surface, pairs: Pairs):
    """Clamp every surface vertex of iterate q: its motion from its anchor beyond its body's mean
    motion to its bound, the mean motion to the body's (body_motion); counts the clamped vertices
    and flags that a bound held. Pinned vertices follow their targets unclamped."""
    s = wp.tid()
    i = surface.vertex[s]
    if pinned[i] != 0:
        return
    b = surface.vertex_body[s]
    shift = pairs.body_shift[b]
    move = pairs.body_move[b]
    deviation = q[i] - pairs.anchor[s] - shift
    length = wp.length(deviation)
    bound = pairs.bound[s]
    clamped = length > bound
    if clamped:
        deviation = deviation * (bound / length)
        pairs.bound_hit[0] = 1
    if clamped or wp.length(shift) > pairs.body_bound[b]:  # body_motion's test
        q[i] = pairs.anchor[s] + move + deviation
        pairs.hits[s] = pairs.hits[s] + 1


# -- refreshes: new bounds from the lists at the current iterate, without a detection ------
# a refresh finds the lists too old once a surface vertex moved this fraction of the keep distance
STALE = wp.constant(0.25)


@wp.kernel
def displacement(q: wp.array(dtype=Vec3), surface: Surface, pairs: Pairs):
    """How far every surface vertex moved since the last detection (m)."""
    s = wp.tid()
    pairs.moved[s] = wp.length(q[surface.vertex[s]] - pairs.origin[s])


@wp.kernel
def largest_displacement(surface: Surface, pairs: Pairs):
    """The largest of those (one thread, a fixed order); flags the lists stale beyond STALE."""
    largest = Real(0.0)
    for s in range(pairs.moved.shape[0]):
        largest = wp.max(largest, pairs.moved[s])
    pairs.moved_max[0] = largest
    if largest > Real(STALE) * surface.keep:
        pairs.stale[0] = 1


@wp.func
def moved_of(surface: Surface, pairs: Pairs, particle: int):
    return pairs.moved[surface.surface_index[particle]]


@wp.kernel
def refresh_vertex_slacks(q: wp.array(dtype=Vec3), surface: Surface, pairs: Pairs):
    """A surface vertex's slacks now: its listed pairs measured at q, the pairs left out bounded by
    their slack at the detection less what the two sides moved since (at most its own motion and
    the largest)."""
    s = wp.tid()
    lost = pairs.moved[s] + pairs.moved_max[0]
    slack = pairs.vertex_unlisted[s] - lost
    cross = pairs.vertex_unlisted_cross[s] - lost
    for j in range(wp.min(pairs.vertex_count[s], surface.capacity)):
        t = pairs.vertex_triangles[s, j]
        pair = proximity.pair_slack(proximity.vertex_triangle_distance(surface, q, surface.vertex[s], t),
                                    proximity.vertex_triangle_gap(surface, surface.vertex[s], t))
        slack = wp.min(slack, pair)
        if surface.vertex_body[s] != surface.triangle_body[t]:
            cross = wp.min(cross, pair)
    pairs.vertex_slack[s] = slack
    pairs.vertex_cross[s] = cross


@wp.kernel
def refresh_triangle_slacks(q: wp.array(dtype=Vec3), surface: Surface, pairs: Pairs):
    """A triangle's slacks now (as refresh_vertex_slacks, its own motion the most of its corners')."""
    t = wp.tid()
    tri = surface.triangle[t]
    own = wp.max(moved_of(surface, pairs, tri[0]), wp.max(moved_of(surface, pairs, tri[1]),
                                                           moved_of(surface, pairs, tri[2])))
    lost = own + pairs.moved_max[0]
    slack = pairs.triangle_unlisted[t] - lost
    cross = pairs.triangle_unlisted_cross[t] - lost
    for j in range(wp.min(pairs.triangle_count[t], surface.capacity)):
        s = pairs.triangle_vertices[t, j]
        pair = proximity.pair_slack(
            proximity.vertex_triangle_distance(surface, q, surface.vertex[s], t),
            proximity.vertex_triangle_gap(surface, surface.vertex[s], t))
        slack = wp.min(slack, pair)
        if surface.vertex_body[s] != surface.triangle_body[t]:
            cross = wp.min(cross, pair)
    pairs.triangle_slack[t] = slack
    pairs.triangle_cross[t] = cross


@wp.kernel
def refresh_edge_slacks(q: wp.array(dtype=Vec3), surface: Surface, pairs: Pairs):
    """An edge's slacks now (as refresh_vertex_slacks, its own motion the more of its ends')."""
    e = wp.tid()
    ends = surface.edge[e]
    lost = wp.max(moved_of(surface, pairs, ends[0]), moved_of(surface, pairs, ends[1])) + pairs.moved_max[0]
    slack = pairs.edge_unlisted[e] - lost
    cross = pairs.edge_unlisted_cross[e] - lost
    for j in range(wp.min(pairs.edge_count[e], surface.capacity)):
        f = pairs.edge_edges[e, j]
        pair = proximity.pair_slack(proximity.edge_pair_distance(surface, q, e, f),
                                    proximity.edge_edge_gap(surface, e, f))
        slack = wp.min(slack, pair)
        if surface.edge_body[e] != surface.edge_body[f]:
            cross = wp.min(cross, pair)
    pairs.edge_slack[e] = slack
    pairs.edge_cross[e] = cross
