"""Proximity between the contact surface's primitives (docs/design.md, "Contact between bodies"):
vertex–triangle and edge–edge distances, their detection through Warp BVHs into fixed
per-primitive candidate lists (each pair recorded from both sides, so that every vertex gathers
its own contacts without atomics), the per-vertex displacement bounds that keep the surfaces
apart, and the clamp of an iterate to them."""

import warp as wp

from frepd.physics.surface_contact import INSIDE_SLACK, REST_NEIGHBOURS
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
    surface_index: wp.array(dtype=wp.int32)  # particle -> surface vertex (-1: none)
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
    start: wp.array(dtype=Vec3)  # every particle at the step's start (m); iterates are moves from there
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
    vertex_unlisted: wp.array(dtype=Real)  # the same two over the pairs the lists left out
    vertex_unlisted_cross: wp.array(dtype=Real)
    triangle_vertices: wp.array2d(dtype=wp.int32)  # triangle -> surface vertices near it
    triangle_count: wp.array(dtype=wp.int32)
    triangle_slack: wp.array(dtype=Real)
    triangle_cross: wp.array(dtype=Real)
    triangle_unlisted: wp.array(dtype=Real)
    triangle_unlisted_cross: wp.array(dtype=Real)
    edge_edges: wp.array2d(dtype=wp.int32)  # edge -> edges near it
    edge_count: wp.array(dtype=wp.int32)
    edge_slack: wp.array(dtype=Real)
    edge_cross: wp.array(dtype=Real)
    edge_unlisted: wp.array(dtype=Real)
    edge_unlisted_cross: wp.array(dtype=Real)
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
    detections: wp.array(dtype=wp.int32)  # [0] detections, [1] refreshes in this step
    origin: wp.array(dtype=Vec3)  # surface vertex position at the last detection (m)
    moved: wp.array(dtype=Real)  # its distance from there at the last refresh (m)
    moved_max: wp.array(dtype=Real)  # [0] the largest of those (m; 0 at a detection)
    stale: wp.array(dtype=wp.int32)  # [0] = 1 once a refresh found the lists too old


# -- distances ----------------------------------------------------------------------------
@wp.func
def at(surface: Surface, q: wp.array(dtype=Vec3), p: int) -> Vec3:
    """Particle p's position (m): the step's start plus its move in iterate q."""
    return surface.start[p] + q[p]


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
def tally(pair: Real, other_body: bool, listed: bool, slack: Real, cross: Real, unlisted: Real,
          unlisted_cross: Real):
    """The smallest slacks (m) of a primitive's pairs with one pair (slack ``pair``) more: over
    all, over those with another body, and the same two over the pairs left out of the lists."""
    slack = wp.min(slack, pair)
    if other_body:
        cross = wp.min(cross, pair)
    if not listed:
        unlisted = wp.min(unlisted, pair)
        if other_body:
            unlisted_cross = wp.min(unlisted_cross, pair)
    return slack, cross, unlisted, unlisted_cross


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
def vertex_triangle_distance(surface: Surface, q: wp.array(dtype=Vec3), p: int, t: int):
    """Distance (m) between particle p and triangle t of the surface at iterate q."""
    tri = surface.triangle[t]
    return point_triangle_distance(at(surface, q, p), at(surface, q, tri[0]), at(surface, q, tri[1]),
                                   at(surface, q, tri[2]))


@wp.func
def edge_pair_distance(surface: Surface, q: wp.array(dtype=Vec3), e: int, f: int):
    """Distance (m) between edges e and f, computed in one order whichever side asks (bitwise
    the same for both)."""
    lo = wp.min(e, f)
    hi = wp.max(e, f)
    a = surface.edge[lo]
    b = surface.edge[hi]
    return segment_distance(at(surface, q, a[0]), at(surface, q, a[1]), at(surface, q, b[0]), at(surface, q, b[1]))
