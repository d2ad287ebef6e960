"""Proximity between the contact surface's primitives (docs/design.md, "Contact between bodies"):
vertex–triangle and edge–edge distances, their detection through Warp BVHs into fixed
per-primitive candidate lists (each pair recorded from both sides, so that every vertex gathers
its own contacts without atomics), the per-vertex displacement bounds that keep the surfaces
apart, and the clamp of an iterate to them."""

import warp as wp

from frepd.physics.surface_contact import BOUND_FRACTION, INSIDE_SLACK, REST_NEIGHBOURS
from frepd.precision import scalar_types

T = scalar_types(__name__)
Real, Vec3 = T.Real, T.Vec3

# the float32 boxes of the BVH queries are widened by this fraction and length (m) so that float64
# positions rounded into them miss no pair within the query distance
BOX_PAD_FRACTION = wp.constant(1.0e-5)
BOX_PAD = wp.constant(1.0e-6)
UNBOUNDED = wp.constant(1.0e30)  # a slack or bound with nothing to limit it (m)


@wp.struct
class Surface:
    """The contact surface on the device (physics.surface_contact.ContactSurface; particles in the
    internal order) with its BVHs and the settings detection and forces read."""

    vertex: wp.array(dtype=wp.int32)  # surface vertex -> particle
    vertex_body: wp.array(dtype=wp.int32)
    triangle: wp.array(dtype=wp.vec3i)  # particles
    triangle_body: wp.array(dtype=wp.int32)
    edge: wp.array(dtype=wp.vec2i)  # particles
    edge_body: wp.array(dtype=wp.int32)
    vertex_triangle_offsets: wp.array(dtype=wp.int32)  # surface vertex -> its triangles (CSR)
    vertex_triangles: wp.array(dtype=wp.int32)
    vertex_edge_offsets: wp.array(dtype=wp.int32)  # surface vertex -> its edges (CSR)
    vertex_edges: wp.array(dtype=wp.int32)
    body_vertex_offsets: wp.array(dtype=wp.int32)  # body -> its surface vertices (CSR)
    body_vertices: wp.array(dtype=wp.int32)
    body_self: wp.array(dtype=wp.int32)  # 1: the body's self-contact is on
    body_other: wp.array(dtype=wp.int32)  # 1: the body touches other bodies
    rest: wp.array(dtype=Vec3)  # rest positions of the particles (m)
    offset: wp.array(dtype=Real)  # contact offsets of the particles (m)
    mass: wp.array(dtype=Real)  # particle masses (kg)
    diagonal: wp.array(dtype=Real)  # K_ii of the particles (N/m)
    triangle_bvh: wp.uint64
    edge_bvh: wp.uint64
    point_bvh: wp.uint64
    thickness: Real  # gap beyond the offsets (m)
    margin: Real  # where the force starts beyond the gap (m)
    query: Real  # query distance (m)
    keep: Real  # pairs closer than their gap plus this go in the lists (m); farther ones only bound
    free_slack: Real  # slack of a vertex with no pair within the query distance (m)
    stiffness: Real  # contact weight per Jacobi diagonal of the two sides in series
    friction: Real
    capacity: int


@wp.struct
class Pairs:
    """The candidate lists of the last detection and the bounds it set."""

    vertex_triangles: wp.array2d(dtype=wp.int32)  # surface vertex -> triangles near it
    vertex_count: wp.array(dtype=wp.int32)  # found (above the capacity: overflow)
    vertex_slack: wp.array(dtype=Real)  # smallest slack of its pairs (m)
    vertex_cross: wp.array(dtype=Real)  # the same over its pairs with other bodies
    triangle_vertices: wp.array2d(dtype=wp.int32)  # triangle -> surface vertices near it
    triangle_count: wp.array(dtype=wp.int32)
    triangle_slack: wp.array(dtype=Real)
    triangle_cross: wp.array(dtype=Real)
    edge_edges: wp.array2d(dtype=wp.int32)  # edge -> edges near it
    edge_count: wp.array(dtype=wp.int32)
    edge_slack: wp.array(dtype=Real)
    edge_cross: wp.array(dtype=Real)
    anchor: wp.array(dtype=Vec3)  # surface vertex position at the detection (m)
    bound: wp.array(dtype=Real)  # how far it may move from there, beyond its body's mean motion (m)
    cross: wp.array(dtype=Real)  # smallest slack of the pairs with other bodies it is in (m)
    body_lower: wp.array(dtype=Vec3)  # box of each body's surface at the detection (m)
    body_upper: wp.array(dtype=Vec3)
    body_bound: wp.array(dtype=Real)  # how far a body's mean motion may go (m)
    body_shift: wp.array(dtype=Vec3)  # mean motion of each body's surface vertices in the iterate (m)
    body_move: wp.array(dtype=Vec3)  # that motion within the body's bound (m)
    hits: wp.array(dtype=wp.int32)  # clamps of the surface vertex in this step
    bound_hit: wp.array(dtype=wp.int32)  # [0] = 1 once a bound held an update since the detection
    detections: wp.array(dtype=wp.int32)  # [0] detections in this step


# -- distances ----------------------------------------------------------------------------
@wp.func
def triangle_closest(p: Vec3, a: Vec3, b: Vec3, c: Vec3):
    """Barycentric weights (of a, b, c) of the point of triangle abc closest to p (Ericson,
    Real-Time Collision Detection, 5.1.5)."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= Real(0.0) and d2 <= Real(0.0):
        return Vec3(Real(1.0), Real(0.0), Real(0.0))
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= Real(0.0) and d4 <= d3:
        return Vec3(Real(0.0), Real(1.0), Real(0.0))
    vc = d1 * d4 - d3 * d2
    if vc <= Real(0.0) and d1 >= Real(0.0) and d3 <= Real(0.0):
        v = d1 / (d1 - d3)
        return Vec3(Real(1.0) - v, v, Real(0.0))
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= Real(0.0) and d5 <= d6:
        return Vec3(Real(0.0), Real(0.0), Real(1.0))
    vb = d5 * d2 - d1 * d6
    if vb <= Real(0.0) and d2 >= Real(0.0) and d6 <= Real(0.0):
        w = d2 / (d2 - d6)
        return Vec3(Real(1.0) - w, Real(0.0), w)
    va = d3 * d6 - d5 * d4
    if va <= Real(0.0) and (d4 - d3) >= Real(0.0) and (d5 - d6) >= Real(0.0):
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return Vec3(Real(0.0), Real(1.0) - w, w)
    denom = Real(1.0) / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    return Vec3(Real(1.0) - v - w, v, w)


@wp.func
def point_triangle_distance(p: Vec3, a: Vec3, b: Vec3, c: Vec3):
    """Distance (m) from p to triangle abc."""
    w = triangle_closest(p, a, b, c)
    return wp.length(p - (a * w[0] + b * w[1] + c * w[2]))


@wp.func
def segments_closest(p0: Vec3, p1: Vec3, q0: Vec3, q1: Vec3):
    """Parameters (s on p0p1, t on q0q1, each in [0, 1]) of the closest points of two segments
    (Ericson, 5.1.9; a degenerate segment is its first point)."""
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = wp.dot(d1, d1)
    e = wp.dot(d2, d2)
    f = wp.dot(d2, r)
    tiny = Real(1.0e-30)
    if a <= tiny and e <= tiny:
        return Real(0.0), Real(0.0)
    if a <= tiny:
        return Real(0.0), wp.clamp(f / e, Real(0.0), Real(1.0))
    c = wp.dot(d1, r)
    if e <= tiny:
        return wp.clamp(-c / a, Real(0.0), Real(1.0)), Real(0.0)
    b = wp.dot(d1, d2)
    denom = a * e - b * b
    s = Real(0.0)
    if denom > tiny * a * e:
        s = wp.clamp((b * f - c * e) / denom, Real(0.0), Real(1.0))
    t = (b * s + f) / e
    if t < Real(0.0):
        t = Real(0.0)
        s = wp.clamp(-c / a, Real(0.0), Real(1.0))
    elif t > Real(1.0):
        t = Real(1.0)
        s = wp.clamp((b - c) / a, Real(0.0), Real(1.0))
    return s, t


@wp.func
def segment_distance(p0: Vec3, p1: Vec3, q0: Vec3, q1: Vec3):
    """Distance (m) between segments p0p1 and q0q1."""
    s, t = segments_closest(p0, p1, q0, q1)
    return wp.length(p0 + (p1 - p0) * s - (q0 + (q1 - q0) * t))


@wp.func
def pair_slack(distance: Real, gap: Real):
    """How much closer a pair may come (m): to its gap, or, once inside it, by a fraction of its
    distance (never through each other)."""
    return wp.max(distance - gap, Real(INSIDE_SLACK) * distance)


@wp.func
def triangle_offset(surface: Surface, t: int):
    """The largest contact offset (m) of triangle t's corners."""
    tri = surface.triangle[t]
    return wp.max(surface.offset[tri[0]], wp.max(surface.offset[tri[1]], surface.offset[tri[2]]))


@wp.func
def edge_offset(surface: Surface, e: int):
    """The larger contact offset (m) of edge e's ends."""
    edge = surface.edge[e]
    return wp.max(surface.offset[edge[0]], surface.offset[edge[1]])


@wp.func
def vertex_triangle_gap(surface: Surface, p: int, t: int):
    """The distance (m) contact keeps between particle p and triangle t."""
    return surface.offset[p] + triangle_offset(surface, t) + surface.thickness


@wp.func
def edge_edge_gap(surface: Surface, e: int, f: int):
    """The distance (m) contact keeps between edges e and f."""
    return edge_offset(surface, e) + edge_offset(surface, f) + surface.thickness


# -- which pairs count ----------------------------------------------------------------------
@wp.func
def bodies_touch(surface: Surface, a: int, b: int):
    """Whether bodies a and b (a == b: a body and itself) may be in contact."""
    if a == b:
        return surface.body_self[a] != 0
    return surface.body_other[a] != 0 and surface.body_other[b] != 0


@wp.func
def vertex_triangle_counts(surface: Surface, s: int, t: int):
    """Whether surface vertex s and triangle t form a contact pair: their bodies touch, and within
    one body the vertex is no corner of the triangle and they are not neighbours at rest (closer
    than REST_NEIGHBOURS times their contact distance: the geometric n-ring filter)."""
    p = surface.vertex[s]
    bp = surface.vertex_body[s]
    bt = surface.triangle_body[t]
    if not bodies_touch(surface, bp, bt):
        return False
    if bp != bt:
        return True
    tri = surface.triangle[t]
    if tri[0] == p or tri[1] == p or tri[2] == p:
        return False
    reach = Real(REST_NEIGHBOURS) * (vertex_triangle_gap(surface, p, t) + surface.margin)
    r = surface.rest
    return point_triangle_distance(r[p], r[tri[0]], r[tri[1]], r[tri[2]]) >= reach


@wp.func
def edge_edge_counts(surface: Surface, e: int, f: int):
    """Whether edges e and f form a contact pair (as :func:`vertex_triangle_counts`; edges sharing
    an end never do)."""
    if e == f or not bodies_touch(surface, surface.edge_body[e], surface.edge_body[f]):
        return False
    if surface.edge_body[e] != surface.edge_body[f]:
        return True
    a = surface.edge[e]
    b = surface.edge[f]
    if a[0] == b[0] or a[0] == b[1] or a[1] == b[0] or a[1] == b[1]:
        return False
    reach = Real(REST_NEIGHBOURS) * (edge_edge_gap(surface, e, f) + surface.margin)
    r = surface.rest
    return segment_distance(r[a[0]], r[a[1]], r[b[0]], r[b[1]]) >= reach


@wp.func
def edge_pair_distance(surface: Surface, q: wp.array(dtype=Vec3), e: int, f: int):
    """Distance (m) between edges e and f, computed in one order whichever side asks (bitwise
    the same for both)."""
    lo = wp.min(e, f)
    hi = wp.max(e, f)
    a = surface.edge[lo]
    b = surface.edge[hi]
    return segment_distance(q[a[0]], q[a[1]], q[b[0]], q[b[1]])


# -- detection ----------------------------------------------------------------------------
@wp.func
def group_root(surface: Surface, bvh: wp.uint64, b: int, c: int):
    """The root of body c's primitives in a BVH grouped by body, or -2 when body b cannot touch
    body c (or c has no contact surface): then its subtree is not searched."""
    if surface.body_vertex_offsets[c + 1] == surface.body_vertex_offsets[c] or not bodies_touch(surface, b, c):
        return -2
    return wp.bvh_get_group_root(bvh, c)


@wp.func
def query_box(lower: Vec3, upper: Vec3, grow: Real):
    """The float32 box [lower, upper] grown by ``grow`` (m), padded against rounding."""
    lo = wp.vec3f(float(lower[0]), float(lower[1]), float(lower[2]))
    hi = wp.vec3f(float(upper[0]), float(upper[1]), float(upper[2]))
    size = wp.max(wp.max(wp.abs(lo[0]), wp.abs(lo[1])), wp.max(wp.abs(lo[2]), wp.max(wp.abs(hi[0]),
                  wp.max(wp.abs(hi[1]), wp.abs(hi[2])))))
    pad = float(grow) + BOX_PAD_FRACTION * size + BOX_PAD
    g = wp.vec3f(pad, pad, pad)
    return lo - g, hi + g


@wp.kernel
def primitive_boxes(q: wp.array(dtype=Vec3), surface: Surface, triangle_lower: wp.array(dtype=wp.vec3f),
                    triangle_upper: wp.array(dtype=wp.vec3f), edge_lower: wp.array(dtype=wp.vec3f),
                    edge_upper: wp.array(dtype=wp.vec3f), point_lower: wp.array(dtype=wp.vec3f),
                    point_upper: wp.array(dtype=wp.vec3f)):
    """The BVHs' boxes of every triangle, edge and surface vertex at positions q (thread i serves
    triangle i, edge i and vertex i where they exist)."""
    i = wp.tid()
    if i < surface.triangle.shape[0]:
        tri = surface.triangle[i]
        a = q[tri[0]]
        b = q[tri[1]]
        c = q[tri[2]]
        lo, hi = query_box(wp.min(a, wp.min(b, c)), wp.max(a, wp.max(b, c)), Real(0.0))
        triangle_lower[i] = lo
        triangle_upper[i] = hi
    if i < surface.edge.shape[0]:
        edge = surface.edge[i]
        lo, hi = query_box(wp.min(q[edge[0]], q[edge[1]]), wp.max(q[edge[0]], q[edge[1]]), Real(0.0))
        edge_lower[i] = lo
        edge_upper[i] = hi
    if i < surface.vertex.shape[0]:
        x = q[surface.vertex[i]]
        lo, hi = query_box(x, x, Real(0.0))
        point_lower[i] = lo
        point_upper[i] = hi


@wp.kernel
def detect_vertex_triangles(q: wp.array(dtype=Vec3), surface: Surface, pairs: Pairs):
    """For every surface vertex, the triangles within the query distance that it forms a pair with
    (the first ``capacity`` kept) and the smallest slack of all of them."""
    s = wp.tid()
    x = q[surface.vertex[s]]
    lo, hi = query_box(x, x, surface.query)
    t = int(0)
    count = int(0)
    slack = surface.free_slack
    cross = Real(UNBOUNDED)  # pairs with other bodies beyond the query distance: set_body_bounds
    for group in range(surface.body_self.shape[0]):
        root = group_root(surface, surface.triangle_bvh, surface.vertex_body[s], group)
        if root == -2:
            continue
        query = wp.bvh_query_aabb(surface.triangle_bvh, lo, hi, root)
        while wp.bvh_query_next(query, t):
            tri = surface.triangle[t]
            d = point_triangle_distance(x, q[tri[0]], q[tri[1]], q[tri[2]])
            if d >= surface.query or not vertex_triangle_counts(surface, s, t):
                continue
            gap = vertex_triangle_gap(surface, surface.vertex[s], t)
            pair = pair_slack(d, gap)
            slack = wp.min(slack, pair)
            if surface.vertex_body[s] != surface.triangle_body[t]:
                cross = wp.min(cross, pair)
            if d >= gap + surface.keep:
                continue
            if count < surface.capacity:
                pairs.vertex_triangles[s, count] = t
            count += 1
    pairs.vertex_count[s] = count
    pairs.vertex_slack[s] = slack
    pairs.vertex_cross[s] = cross


@wp.kernel
def detect_triangle_vertices(q: wp.array(dtype=Vec3), surface: Surface, pairs: Pairs):
    """For every triangle, the surface vertices it forms a pair with: the vertex–triangle pairs
    again, from the triangle's side (the same test, so the same pairs)."""
    t = wp.tid()
    tri = surface.triangle[t]
    a = q[tri[0]]
    b = q[tri[1]]
    c = q[tri[2]]
    lo, hi = query_box(wp.min(a, wp.min(b, c)), wp.max(a, wp.max(b, c)), surface.query)
    s = int(0)
    count = int(0)
    slack = surface.free_slack
    cross = Real(UNBOUNDED)  # pairs with other bodies beyond the query distance: set_body_bounds
    for group in range(surface.body_self.shape[0]):
        root = group_root(surface, surface.point_bvh, surface.triangle_body[t], group)
        if root == -2:
            continue
        query = wp.bvh_query_aabb(surface.point_bvh, lo, hi, root)
        while wp.bvh_query_next(query, s):
            d = point_triangle_distance(q[surface.vertex[s]], a, b, c)
            if d >= surface.query or not vertex_triangle_counts(surface, s, t):
                continue
            gap = vertex_triangle_gap(surface, surface.vertex[s], t)
            pair = pair_slack(d, gap)
            slack = wp.min(slack, pair)
            if surface.vertex_body[s] != surface.triangle_body[t]:
                cross = wp.min(cross, pair)
            if d >= gap + surface.keep:
                continue
            if count < surface.capacity:
                pairs.triangle_vertices[t, count] = s
            count += 1
    pairs.triangle_count[t] = count
    pairs.triangle_slack[t] = slack
    pairs.triangle_cross[t] = cross


@wp.kernel
def detect_edges(q: wp.array(dtype=Vec3), surface: Surface, pairs: Pairs):
    """For every edge, the edges it forms a pair with (recorded by both, the distance computed in
    one order)."""
    e = wp.tid()
    edge = surface.edge[e]
    lo, hi = query_box(wp.min(q[edge[0]], q[edge[1]]), wp.max(q[edge[0]], q[edge[1]]), surface.query)
    f = int(0)
    count = int(0)
    slack = surface.free_slack
    cross = Real(UNBOUNDED)  # pairs with other bodies beyond the query distance: set_body_bounds
    a0 = q[edge[0]]
    a1 = q[edge[1]]
    middle = (a0 + a1) * Real(0.5)
    half = Real(0.5) * wp.length(a1 - a0)
    for group in range(surface.body_self.shape[0]):
        root = group_root(surface, surface.edge_bvh, surface.edge_body[e], group)
        if root == -2:
            continue
        query = wp.bvh_query_aabb(surface.edge_bvh, lo, hi, root)
        while wp.bvh_query_next(query, f):
            other = surface.edge[f]
            if f == e or other[0] == edge[0] or other[0] == edge[1] or other[1] == edge[0] or other[1] == edge[1]:
                continue  # (adjacent edges never pair: edge_edge_counts)
            b0 = q[other[0]]
            b1 = q[other[1]]
            # a lower bound of the distance from the midpoints rejects most candidates cheaply
            if wp.length((b0 + b1) * Real(0.5) - middle) - half - Real(0.5) * wp.length(b1 - b0) >= surface.query:
                continue
            d = edge_pair_distance(surface, q, e, f)
            if d >= surface.query or not edge_edge_counts(surface, e, f):
                continue
            gap = edge_edge_gap(surface, e, f)
            pair = pair_slack(d, gap)
            slack = wp.min(slack, pair)
            if surface.edge_body[e] != surface.edge_body[f]:
                cross = wp.min(cross, pair)
            if d >= gap + surface.keep:
                continue
            if count < surface.capacity:
                pairs.edge_edges[e, count] = f
            count += 1
    pairs.edge_count[e] = count
    pairs.edge_slack[e] = slack
    pairs.edge_cross[e] = cross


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
