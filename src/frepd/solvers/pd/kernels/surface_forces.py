"""Contact forces between surface primitives at an iterate (docs/design.md, "Contact between
bodies"): for every vertex–triangle and edge–edge pair of the candidate lists closer than its gap
plus the margin, a PD contact constraint of weight k pushes the two apart along their separation
(force k·depth), with Coulomb friction on their relative tangential motion over the step (at most
μ times the normal force). One thread per surface vertex gathers the pairs it is in from its own
lists (as the vertex, a triangle corner, an edge end): the same pair is evaluated bitwise the same
by each of its vertices, so the forces balance exactly and need no atomics. The weights k go into
the Jacobi diagonal (the residual kernel adds them), the normal terms' energy into the objective."""

import warp as wp

from frepd.precision import precision_of, scalar_types
from frepd.solvers.pd.kernels import load

T = scalar_types(__name__)
Real, Vec3 = T.Real, T.Vec3
proximity = load("proximity", precision_of(__name__))
Surface, Pairs = proximity.Surface, proximity.Pairs

# -(2 ln ½ + 4(-½)/½ - 1): the barrier's curvature at half the margin per unit κ
BARRIER_AT_HALF = wp.constant(6.386294361)
# below this fraction of the margin the barrier follows the distance of the base surfaces instead
CLEARANCE_FLOOR = wp.constant(1.0e-2)
# static friction's spring, in units of the pair's weight scale k: a sticking pair creeps by the
# tangential force over it per step
STICK = wp.constant(8.0)


@wp.func
def pair_weight(surface: Surface, inv_dt2: Real, a: Real, b: Real):
    """The contact weight k (N/m) between two sides of Jacobi diagonals a and b (N/m, m/h² + K_ii of
    a vertex or the mean of a primitive's): ``stiffness`` times the two in series, so a contact is
    about as stiff as the material next to it."""
    return surface.stiffness * a * b / (a + b)


@wp.func
def vertex_diagonal(surface: Surface, inv_dt2: Real, p: int):
    """m/h² + K_ii (N/m) of particle p."""
    return surface.mass[p] * inv_dt2 + surface.diagonal[p]


@wp.func
def separation(diff: Vec3, fallback: Vec3):
    """(distance, unit normal) of a separation vector; ``fallback`` when it is zero."""
    d = wp.length(diff)
    if d > Real(0.0):
        return d, diff / d
    return d, wp.normalize(fallback)


@wp.func
def pair_force(diff: Vec3, fallback: Vec3, gap: Real, relative_motion: Vec3, k: Real, surface: Surface):
    """(force on the first side (N), Jacobi weight (N/m), energy (J), active) of a pair separated by
    ``diff`` (m, from the second side to the first) whose relative motion over the step is
    ``relative_motion`` (m), with the weight scale k (N/m).

    Normal: the barrier of incremental potential contact on the clearance c = d - gap below the
    margin ĉ, b(c) = -κ (c - ĉ)² ln(c / ĉ), κ = k / BARRIER_AT_HALF so that b''(ĉ/2) = k: smooth
    where it starts (b' = b'' = 0 at ĉ) and unbounded as c -> 0, so a converged step never closes the
    gap. Friction: Coulomb on the tangential motion, a stick spring STICK·k limited to μ times the normal
    force; its weight fades in with the normal force (no jump where the pair starts)."""
    d, n = separation(diff, fallback)
    margin = surface.margin
    c = d - gap
    if c >= margin:
        return Vec3(), Real(0.0), Real(0.0), False
    # below CLEARANCE_FLOOR margins (inside the gap: the bounds let a pair in by a fraction of its
    # distance) the barrier's variable is the distance itself, scaled to meet the clearance there,
    # so the push still grows without bound as the base surfaces close
    floor = Real(CLEARANCE_FLOOR) * margin
    slope = Real(1.0)
    if c < floor:
        slope = floor / (gap + floor)
        c = wp.max(d, Real(1.0e-9) * margin) * slope
    kappa = k / Real(BARRIER_AT_HALF)
    u = c - margin
    log = wp.log(c / margin)
    normal = kappa * (Real(2.0) * u * log + u * u / c) * slope  # -db/dd >= 0
    curvature = -kappa * (Real(2.0) * log + Real(4.0) * u / c - u * u / (c * c)) * slope * slope
    slip = relative_motion - n * wp.dot(relative_motion, n)
    stick = Real(STICK) * k
    friction = slip * (-stick)
    limit = surface.friction * normal
    length = wp.length(friction)
    if length > limit:
        friction = friction * (limit / length)
    weight = curvature + wp.min(stick, normal / margin)
    return n * normal + friction, weight, -kappa * u * u * log, True


@wp.func
def vertex_triangle_force(surface: Surface, q: wp.array(dtype=Vec3), inv_dt2: Real, s: int, t: int):
    """(force on the vertex (N), barycentric weights of the triangle's point, weight k (N/m),
    energy (J), active) of the pair of surface vertex s and triangle t."""
    p = surface.vertex[s]
    tri = surface.triangle[t]
    a = proximity.at(surface, q, tri[0])
    b = proximity.at(surface, q, tri[1])
    c = proximity.at(surface, q, tri[2])
    x = proximity.at(surface, q, p)
    w = proximity.triangle_closest(x, a, b, c)
    closest = a * w[0] + b * w[1] + c * w[2]
    slip = q[p] - (q[tri[0]] * w[0] + q[tri[1]] * w[1] + q[tri[2]] * w[2])  # relative motion over the step
    corners = (vertex_diagonal(surface, inv_dt2, tri[0]) + vertex_diagonal(surface, inv_dt2, tri[1])
               + vertex_diagonal(surface, inv_dt2, tri[2])) / Real(3.0)
    k = pair_weight(surface, inv_dt2, vertex_diagonal(surface, inv_dt2, p), corners)
    gap = proximity.vertex_triangle_gap(surface, p, t)
    force, weight, energy, active = pair_force(x - closest, wp.cross(b - a, c - a), gap, slip, k, surface)
    return force, w, weight, energy, active


@wp.func
def edge_edge_force(surface: Surface, q: wp.array(dtype=Vec3), inv_dt2: Real, e: int, f: int):
    """(force on edge min(e, f) (N), its parameter, the other's parameter, weight k (N/m), energy
    (J), active) of the pair of edges e and f, computed in the order (min, max)."""
    lo = wp.min(e, f)
    hi = wp.max(e, f)
    a = surface.edge[lo]
    b = surface.edge[hi]
    a0 = proximity.at(surface, q, a[0])
    a1 = proximity.at(surface, q, a[1])
    b0 = proximity.at(surface, q, b[0])
    b1 = proximity.at(surface, q, b[1])
    u, v = proximity.segments_closest(a0, a1, b0, b1)
    pa = a0 + (a1 - a0) * u
    pb = b0 + (b1 - b0) * v
    motion_a = q[a[0]] * (Real(1.0) - u) + q[a[1]] * u
    motion_b = q[b[0]] * (Real(1.0) - v) + q[b[1]] * v
    side_a = Real(0.5) * (vertex_diagonal(surface, inv_dt2, a[0]) + vertex_diagonal(surface, inv_dt2, a[1]))
    side_b = Real(0.5) * (vertex_diagonal(surface, inv_dt2, b[0]) + vertex_diagonal(surface, inv_dt2, b[1]))
    k = pair_weight(surface, inv_dt2, side_a, side_b)
    gap = proximity.edge_edge_gap(surface, lo, hi)
    force, weight, energy, active = pair_force(pa - pb, wp.cross(a1 - a0, b1 - b0), gap, motion_a - motion_b, k,
                                               surface)
    return force, u, v, weight, energy, active


@wp.func
def corner_weight(tri: wp.vec3i, p: int, w: Vec3):
    """The barycentric weight of particle p in a triangle's closest point."""
    if tri[0] == p:
        return w[0]
    if tri[1] == p:
        return w[1]
    return w[2]


@wp.kernel
def surface_forces(q: wp.array(dtype=Vec3), inv_dt2: Real, surface: Surface,
                   pairs: Pairs, force: wp.array(dtype=Vec3), weight: wp.array(dtype=Real),
                   energy: wp.array(dtype=Real)):
    """Contact force (N), Jacobi weight (N/m) and energy share (J) of every surface particle at
    iterate q (other particles keep zeros)."""
    s = wp.tid()
    p = surface.vertex[s]
    total = Vec3()
    diagonal = Real(0.0)
    work = Real(0.0)
    cap = surface.capacity
    for j in range(wp.min(pairs.vertex_count[s], cap)):
        f, w, k, e, active = vertex_triangle_force(surface, q, inv_dt2, s, pairs.vertex_triangles[s, j])
        if active:
            total = total + f
            diagonal = diagonal + Real(2.0) * k
            work = work + e
    for r in range(surface.vertex_triangle_offsets[s], surface.vertex_triangle_offsets[s + 1]):
        t = surface.vertex_triangles[r]
        for j in range(wp.min(pairs.triangle_count[t], cap)):
            f, w, k, e, active = vertex_triangle_force(surface, q, inv_dt2, pairs.triangle_vertices[t, j], t)
            if active:
                c = corner_weight(surface.triangle[t], p, w)
                total = total - f * c
                diagonal = diagonal + Real(2.0) * k * c
    for r in range(surface.vertex_edge_offsets[s], surface.vertex_edge_offsets[s + 1]):
        edge = surface.vertex_edges[r]
        ends = surface.edge[edge]
        for j in range(wp.min(pairs.edge_count[edge], cap)):
            other = pairs.edge_edges[edge, j]
            f, u, v, k, e, active = edge_edge_force(surface, q, inv_dt2, edge, other)
            if active:
                share = u
                if edge > other:  # this edge is the pair's second side
                    share = v
                    f = -f
                if ends[0] == p:
                    share = Real(1.0) - share
                total = total + f * share
                diagonal = diagonal + Real(2.0) * k * share
                work = work + Real(0.25) * e
    force[p] = total
    weight[p] = diagonal
    energy[p] = work


# the step's contact summary (``summary`` array, read back with the step's statistics)
SUMMARY_PAIRS = wp.constant(0)  # pairs closer than their gap plus the margin
SUMMARY_CLEARANCE = wp.constant(1)  # smallest distance between two drawn surfaces of a pair (m)
SUMMARY_BOUND_HITS = wp.constant(2)  # updates a bound held
SUMMARY_OVERFLOWS = wp.constant(3)  # primitives with more pairs than the capacity
SUMMARY_DETECTIONS = wp.constant(4)
SUMMARY_REFRESHES = wp.constant(5)  # bounds refreshed from the lists without a detection
SUMMARY_SIZE = 6


@wp.kernel
def vertex_summary(q: wp.array(dtype=Vec3), surface: Surface, pairs: Pairs, active: wp.array(dtype=wp.int32),
                   clearance: wp.array(dtype=Real), overflows: wp.array(dtype=wp.int32)):
    """Per surface vertex: its active pairs (vertex–triangle ones as the vertex, edge–edge ones at
    the first end of the pair's first edge), the smallest clearance of those pairs (m) and the
    overflowing lists it owns (its own, and those of the triangles and edges it is first of)."""
    s = wp.tid()
    p = surface.vertex[s]
    cap = surface.capacity
    count = int(0)
    nearest = surface.query
    lists = int(0)
    if pairs.vertex_count[s] > cap:
        lists += 1
    for j in range(wp.min(pairs.vertex_count[s], cap)):
        t = pairs.vertex_triangles[s, j]
        d = proximity.vertex_triangle_distance(surface, q, p, t)
        gap = proximity.vertex_triangle_gap(surface, p, t)
        nearest = wp.min(nearest, d - gap + surface.thickness)
        if d < gap + surface.margin:
            count += 1
    for r in range(surface.vertex_triangle_offsets[s], surface.vertex_triangle_offsets[s + 1]):
        t = surface.vertex_triangles[r]
        if surface.triangle[t][0] == p and pairs.triangle_count[t] > cap:
            lists += 1
    for r in range(surface.vertex_edge_offsets[s], surface.vertex_edge_offsets[s + 1]):
        e = surface.vertex_edges[r]
        if surface.edge[e][0] != p:
            continue
        if pairs.edge_count[e] > cap:
            lists += 1
        for j in range(wp.min(pairs.edge_count[e], cap)):
            f = pairs.edge_edges[e, j]
            if f < e:
                continue
            d = proximity.edge_pair_distance(surface, q, e, f)
            gap = proximity.edge_edge_gap(surface, e, f)
            nearest = wp.min(nearest, d - gap + surface.thickness)
            if d < gap + surface.margin:
                count += 1
    active[s] = count
    clearance[s] = nearest
    overflows[s] = lists


@wp.kernel
def summarize(surface: Surface, pairs: Pairs, active: wp.array(dtype=wp.int32), clearance: wp.array(dtype=Real),
              overflows: wp.array(dtype=wp.int32), summary: wp.array(dtype=Real)):
    """The step's contact summary from the per-vertex one, summed in a fixed order (one thread)."""
    count = int(0)
    nearest = surface.query
    hits = int(0)
    lists = int(0)
    for s in range(active.shape[0]):
        count += active[s]
        nearest = wp.min(nearest, clearance[s])
        hits += pairs.hits[s]
        lists += overflows[s]
    summary[SUMMARY_PAIRS] = Real(count)
    summary[SUMMARY_CLEARANCE] = nearest
    summary[SUMMARY_BOUND_HITS] = Real(hits)
    summary[SUMMARY_OVERFLOWS] = Real(lists)
    summary[SUMMARY_DETECTIONS] = Real(pairs.detections[0])
    summary[SUMMARY_REFRESHES] = Real(pairs.detections[1])
