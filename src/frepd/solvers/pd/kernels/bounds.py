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
def set_bounds(q: wp.array(dtype=Vec3), surface: Surface, pairs: Pairs):
    """Each surface vertex's bound (m): BOUND_FRACTION of the smallest slack of the pairs it is in
    (as a vertex, a triangle corner or an edge end), on its motion from its position now (the
    anchor) beyond its body's mean motion; and the smallest slack of its pairs with other bodies."""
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
    if s == 0:
        pairs.bound_hit[0] = 0
        pairs.detections[0] = pairs.detections[0] + 1


@wp.kernel
def body_boxes(q: wp.array(dtype=Vec3), surface: Surface, pairs: Pairs):
    """The box of every body's surface vertices at iterate q (one thread per body)."""
    b = wp.tid()
    lower = Vec3(Real(UNBOUNDED), Real(UNBOUNDED), Real(UNBOUNDED))
    upper = -lower
    for k in range(surface.body_vertex_offsets[b], surface.body_vertex_offsets[b + 1]):
        x = q[surface.vertex[surface.body_vertices[k]]]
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
                nearest = wp.min(nearest, wp.max(d, surface.query) - largest_gap)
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
