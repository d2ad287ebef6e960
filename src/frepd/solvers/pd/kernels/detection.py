"""Detection of the contact surface's vertex–triangle and edge–edge pairs (docs/design.md, "Contact
between bodies"): the BVHs' boxes, and the queries that fill the fixed per-primitive candidate lists
(each pair from both sides) and measure each primitive's smallest slack."""

import warp as wp

from frepd.precision import precision_of, scalar_types
from frepd.solvers.pd.kernels import load

T = scalar_types(__name__)
Real, Vec3 = T.Real, T.Vec3
proximity = load("proximity", precision_of(__name__))
Surface, Pairs, UNBOUNDED = proximity.Surface, proximity.Pairs, proximity.UNBOUNDED
bodies_touch, pair_slack, tally = proximity.bodies_touch, proximity.pair_slack, proximity.tally
point_triangle_distance, edge_pair_distance = proximity.point_triangle_distance, proximity.edge_pair_distance
vertex_triangle_counts, edge_edge_counts = proximity.vertex_triangle_counts, proximity.edge_edge_counts
vertex_triangle_gap, edge_edge_gap = proximity.vertex_triangle_gap, proximity.edge_edge_gap
BOX_PAD_FRACTION, BOX_PAD = proximity.BOX_PAD_FRACTION, proximity.BOX_PAD
at = proximity.at


# -- detection ----------------------------------------------------------------------------
@wp.func
def group_root(surface: Surface, pairs: Pairs, bvh: wp.uint64, b: int, c: int, lo: wp.vec3f, hi: wp.vec3f):
    """The root of body c's primitives in a BVH grouped by body, or -2 when body b cannot touch
    body c, c has no contact surface, or the query box [lo, hi] misses c's box (``pairs.body_lower``
    / ``body_upper``, set just before the detection): then its subtree is not searched."""
    if surface.body_vertex_offsets[c + 1] == surface.body_vertex_offsets[c] or not bodies_touch(surface, b, c):
        return -2
    lower = pairs.body_lower[c]
    upper = pairs.body_upper[c]
    for k in range(3):
        if float(lower[k]) > hi[k] or float(upper[k]) < lo[k]:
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
    """The BVHs' boxes of every triangle, edge and surface vertex at iterate q (thread i serves
    triangle i, edge i and vertex i where they exist)."""
    i = wp.tid()
    if i < surface.triangle.shape[0]:
        tri = surface.triangle[i]
        a = at(surface, q, tri[0])
        b = at(surface, q, tri[1])
        c = at(surface, q, tri[2])
        lo, hi = query_box(wp.min(a, wp.min(b, c)), wp.max(a, wp.max(b, c)), Real(0.0))
        triangle_lower[i] = lo
        triangle_upper[i] = hi
    if i < surface.edge.shape[0]:
        edge = surface.edge[i]
        e0 = at(surface, q, edge[0])
        e1 = at(surface, q, edge[1])
        lo, hi = query_box(wp.min(e0, e1), wp.max(e0, e1), Real(0.0))
        edge_lower[i] = lo
        edge_upper[i] = hi
    if i < surface.vertex.shape[0]:
        x = at(surface, q, surface.vertex[i])
        lo, hi = query_box(x, x, Real(0.0))
        point_lower[i] = lo
        point_upper[i] = hi


@wp.kernel
def detect_vertex_triangles(q: wp.array(dtype=Vec3), surface: Surface, pairs: Pairs):
    """For every surface vertex, the triangles within the query distance that it forms a pair with
    (the first ``capacity`` kept) and the smallest slack of all of them."""
    s = wp.tid()
    x = at(surface, q, surface.vertex[s])
    lo, hi = query_box(x, x, surface.query)
    t = int(0)
    count = int(0)
    slack = surface.free_slack
    cross = Real(UNBOUNDED)  # pairs with other bodies beyond the query distance: set_body_bounds
    unlisted = surface.free_slack  # the same over the pairs left out of the lists (bounds.refresh_*)
    unlisted_cross = Real(UNBOUNDED)
    for group in range(surface.body_self.shape[0]):
        root = group_root(surface, pairs, surface.triangle_bvh, surface.vertex_body[s], group, lo, hi)
        if root == -2:
            continue
        query = wp.bvh_query_aabb(surface.triangle_bvh, lo, hi, root)
        while wp.bvh_query_next(query, t):
            tri = surface.triangle[t]
            d = point_triangle_distance(x, at(surface, q, tri[0]), at(surface, q, tri[1]),
                                        at(surface, q, tri[2]))
            if d >= surface.query or not vertex_triangle_counts(surface, s, t):
                continue
            gap = vertex_triangle_gap(surface, surface.vertex[s], t)
            between = surface.vertex_body[s] != surface.triangle_body[t]
            listed = d < gap + surface.keep and count < surface.capacity
            slack, cross, unlisted, unlisted_cross = tally(pair_slack(d, gap), between, listed, slack, cross,
                                                           unlisted, unlisted_cross)
            if d >= gap + surface.keep:
                continue
            if count < surface.capacity:
                pairs.vertex_triangles[s, count] = t
            count += 1
    pairs.vertex_count[s] = count
    pairs.vertex_slack[s] = slack
    pairs.vertex_cross[s] = cross
    pairs.vertex_unlisted[s] = unlisted
    pairs.vertex_unlisted_cross[s] = unlisted_cross


@wp.kernel
def detect_triangle_vertices(q: wp.array(dtype=Vec3), surface: Surface, pairs: Pairs):
    """For every triangle, the surface vertices it forms a pair with: the vertex–triangle pairs
    again, from the triangle's side (the same test, so the same pairs)."""
    t = wp.tid()
    tri = surface.triangle[t]
    a = at(surface, q, tri[0])
    b = at(surface, q, tri[1])
    c = at(surface, q, tri[2])
    lo, hi = query_box(wp.min(a, wp.min(b, c)), wp.max(a, wp.max(b, c)), surface.query)
    s = int(0)
    count = int(0)
    slack = surface.free_slack
    cross = Real(UNBOUNDED)  # pairs with other bodies beyond the query distance: set_body_bounds
    unlisted = surface.free_slack  # the same over the pairs left out of the lists (bounds.refresh_*)
    unlisted_cross = Real(UNBOUNDED)
    for group in range(surface.body_self.shape[0]):
        root = group_root(surface, pairs, surface.point_bvh, surface.triangle_body[t], group, lo, hi)
        if root == -2:
            continue
        query = wp.bvh_query_aabb(surface.point_bvh, lo, hi, root)
        while wp.bvh_query_next(query, s):
            d = point_triangle_distance(at(surface, q, surface.vertex[s]), a, b, c)
            if d >= surface.query or not vertex_triangle_counts(surface, s, t):
                continue
            gap = vertex_triangle_gap(surface, surface.vertex[s], t)
            between = surface.vertex_body[s] != surface.triangle_body[t]
            listed = d < gap + surface.keep and count < surface.capacity
            slack, cross, unlisted, unlisted_cross = tally(pair_slack(d, gap), between, listed, slack, cross,
                                                           unlisted, unlisted_cross)
            if d >= gap + surface.keep:
                continue
            if count < surface.capacity:
                pairs.triangle_vertices[t, count] = s
            count += 1
    pairs.triangle_count[t] = count
    pairs.triangle_slack[t] = slack
    pairs.triangle_cross[t] = cross
    pairs.triangle_unlisted[t] = unlisted
    pairs.triangle_unlisted_cross[t] = unlisted_cross


@wp.kernel
def detect_edges(q: wp.array(dtype=Vec3), surface: Surface, pairs: Pairs):
    """For every edge, the edges it forms a pair with (recorded by both, the distance computed in
    one order)."""
    e = wp.tid()
    edge = surface.edge[e]
    a0 = at(surface, q, edge[0])
    a1 = at(surface, q, edge[1])
    lo, hi = query_box(wp.min(a0, a1), wp.max(a0, a1), surface.query)
    f = int(0)
    count = int(0)
    slack = surface.free_slack
    cross = Real(UNBOUNDED)  # pairs with other bodies beyond the query distance: set_body_bounds
    unlisted = surface.free_slack  # the same over the pairs left out of the lists (bounds.refresh_*)
    unlisted_cross = Real(UNBOUNDED)
    middle = (a0 + a1) * Real(0.5)
    half = Real(0.5) * wp.length(a1 - a0)
    for group in range(surface.body_self.shape[0]):
        root = group_root(surface, pairs, surface.edge_bvh, surface.edge_body[e], group, lo, hi)
        if root == -2:
            continue
        query = wp.bvh_query_aabb(surface.edge_bvh, lo, hi, root)
        while wp.bvh_query_next(query, f):
            other = surface.edge[f]
            if f == e or other[0] == edge[0] or other[0] == edge[1] or other[1] == edge[0] or other[1] == edge[1]:
                continue  # (adjacent edges never pair: edge_edge_counts)
            b0 = at(surface, q, other[0])
            b1 = at(surface, q, other[1])
            # a lower bound of the distance from the midpoints rejects most candidates cheaply
            if wp.length((b0 + b1) * Real(0.5) - middle) - half - Real(0.5) * wp.length(b1 - b0) >= surface.query:
                continue
            d = edge_pair_distance(surface, q, e, f)
            if d >= surface.query or not edge_edge_counts(surface, e, f):
                continue
            gap = edge_edge_gap(surface, e, f)
            between = surface.edge_body[e] != surface.edge_body[f]
            listed = d < gap + surface.keep and count < surface.capacity
            slack, cross, unlisted, unlisted_cross = tally(pair_slack(d, gap), between, listed, slack, cross,
                                                           unlisted, unlisted_cross)
            if d >= gap + surface.keep:
                continue
            if count < surface.capacity:
                pairs.edge_edges[e, count] = f
            count += 1
    pairs.edge_count[e] = count
    pairs.edge_slack[e] = slack
    pairs.edge_cross[e] = cross
    pairs.edge_unlisted[e] = unlisted
    pairs.edge_unlisted_cross[e] = unlisted_cross
