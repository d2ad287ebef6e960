"""Float64 checks of triangle surfaces: the triangle pairs that intersect, the smallest distance
between two bodies, and whether a scene starts with bodies crossing or nested.

The independent reference for the solver's contact (docs/design.md, "Contact"): numpy only, no
Warp, no code shared with the contact kernels. Broad phase: a k-d tree (scipy) over the centres
of the triangles' boxes. Narrow phase, vectorized: each edge of one triangle against the other
triangle, both ways, by signed volumes, or by a 2-D separating-axis test where the edge lies in
the other triangle's plane; two closed triangles meet exactly when one of these six tests hits.

Triangles that share vertex indices count only where they meet away from what they share. With
one shared corner, that reduces to the two edges opposite it (from the shared corner, a segment
to any other common point leaves one triangle through its opposite edge, inside the other); with
a shared edge, to the two lying in one plane on the same side of it."""

from __future__ import annotations

import numpy as np
from scipy.spatial import KDTree

from frepd.errors import FrepdInputError

COPLANAR_TOLERANCE = 1e-12  # a point this near a plane, relative to twice the pair's largest |coordinate|, is in it
PAIR_BATCH = 1 << 19  # candidate pairs per vectorized batch: bounds the memory to a few hundred MB
DISTANCE_BATCH = 1 << 14  # pairs measured at once, nearest boxes first: the rest are skipped once out of reach
NEXT = np.array([1, 2, 0])  # edge k of a triangle runs from its corner k to its corner NEXT[k]
NO_PAIRS = np.empty((0, 2), np.int64)


def _checked(vertices, triangles, bodies=None):
    """The inputs as float64 vertices, int64 triangles and (if given) int64 body ids, or one
    sentence saying which is malformed."""
    V, T = np.asarray(vertices, dtype=np.float64), np.asarray(triangles)
    if V.ndim != 2 or V.shape[1] != 3 or not np.isfinite(V).all():
        raise FrepdInputError(f"The vertices must be a finite N×3 array of positions in m, not shape {V.shape}.")
    if T.size == 0:
        T = T.reshape(0, 3)
    if T.ndim != 2 or T.shape[1] != 3 or T.dtype.kind not in "iu" or (T.size and (T.min() < 0 or T.max() >= len(V))):
        raise FrepdInputError(f"The triangles must be an M×3 integer array of vertex indices below {len(V)}.")
    if bodies is None:
        return V, T.astype(np.int64)
    B = np.asarray(bodies)
    if B.shape != (len(T),) or (B.size and (B.dtype.kind not in "iu" or B.min() < 0)):
        raise FrepdInputError(f"The bodies must give one non-negative integer id per triangle ({len(T)}).")
    return V, T.astype(np.int64), B.astype(np.int64)


def _overlap(lo: np.ndarray, hi: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether the boxes a and b (index arrays) overlap or touch."""
    return (lo[a] <= hi[b]).all(axis=1) & (lo[b] <= hi[a]).all(axis=1)


def _box_pairs(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Index pairs (K×2, i < j) of the boxes [lo, hi] (M×3 each, m) that overlap or touch.

    A k-d tree over the box centres finds the pairs whose centres lie within twice the largest
    half-size (Chebyshev distance). Boxes over 1.5 times the 90th percentile of the half-sizes
    are left out of it, so that a few big ones do not widen the search for all: each queries the
    tree with its own reach, and they are paired among themselves the same way, in turn."""
    found, ids = [NO_PAIRS], np.arange(len(lo))
    while len(ids) >= 2:
        center, half = (lo[ids] + hi[ids]) / 2, (hi[ids] - lo[ids]).max(axis=1) / 2
        small = half <= 1.5 * np.quantile(half, 0.9)
        slack = 1e-12 * (np.abs(center).max() + half.max())  # the centres' rounding
        tree, reach = KDTree(center[small]), half[small].max() + slack
        found.append(ids[small][tree.query_pairs(2 * reach, p=np.inf, output_type="ndarray")])
        big = np.flatnonzero(~small)
        if len(big):
            hits = tree.query_ball_point(center[big], half[big] + reach, p=np.inf)
            near = np.concatenate([np.asarray(h, dtype=np.int64) for h in hits])
            found.append(np.stack([np.repeat(ids[big], [len(h) for h in hits]), ids[small][near]], axis=1))
        ids = ids[~small]
    pairs = np.sort(np.concatenate(found), axis=1)
    return pairs[_overlap(lo, hi, pairs[:, 0], pairs[:, 1])]


def _planes(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per triangle of ``corners`` (M×3×3, m): its normal (M×3, m², twice its area long), that
    length (M,) and the distance (M,) m from its plane within which a point counts as in it."""
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    return normal, np.linalg.norm(normal, axis=1), COPLANAR_TOLERANCE * 2 * np.abs(corners).max(axis=(1, 2))


def _plane_sides(origin: np.ndarray, normal: np.ndarray, limit: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Per row, the side (-1, 0 in the plane, +1) of the points X (K×n×3, m) against the plane
    through ``origin`` (K×3) with ``normal`` (K×3); |offset · normal| ≤ ``limit`` (K,) is in it."""
    s = np.einsum("kij,kj->ki", X - origin[:, None], normal)
    return (s > limit[:, None]).astype(np.int8) - (s < -limit[:, None])


def _intersecting(corners: np.ndarray, planes, T: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Whether each triangle pair (K×2) meets away from the vertices the two share (K,), given
    every triangle's ``corners`` (M×3×3, m), its ``planes`` (:func:`_planes`) and indices T (M×3)."""
    normal, length, reach = planes
    hit = np.zeros(len(pairs), bool)
    for s in range(0, len(pairs), PAIR_BATCH):
        i, j = pairs[s : s + PAIR_BATCH].T
        A, B, tol = corners[i], corners[j], np.maximum(reach[i], reach[j])
        side_a = _plane_sides(B[:, 0], normal[j], tol * length[j], A)
        side_b = _plane_sides(A[:, 0], normal[i], tol * length[i], B)
        hit[s : s + PAIR_BATCH] = _intersecting_batch(A, B, T[i], T[j], side_a, side_b)
    return hit


def _intersecting_batch(A, B, TA, TB, side_a, side_b) -> np.ndarray:
    """Whether the triangles A and B (K×3×3, m; vertex indices TA, TB K×3) meet away from the
    vertices they share (K,), given the sides (K×3) of each one's corners against the other's plane."""
    shared = TA[:, :, None] == TB[:, None, :]
    free_a, free_b = ~shared.any(axis=2), ~shared.any(axis=1)
    n_shared = 3 - free_a.sum(axis=1)
    hit = n_shared == 3
    fold = np.flatnonzero(n_shared == 2)
    hit[fold] = _folded(A[fold], B[fold], free_a[fold], free_b[fold], side_a[fold], side_b[fold])
    # free corners all strictly on one side of the other's plane: they cannot meet elsewhere
    apart = np.abs((side_b * free_b).sum(axis=1)) == free_b.sum(axis=1)
    apart |= np.abs((side_a * free_a).sum(axis=1)) == free_a.sum(axis=1)
    live = (n_shared <= 1) & ~apart
    flat = np.flatnonzero(live & (n_shared == 0) & (side_a == 0).all(axis=1) & (side_b == 0).all(axis=1))
    hit[flat], live[flat] = _coplanar_overlap(A[flat], B[flat]), False
    for X, Y, side, free in ((B, A, side_b, free_b), (A, B, side_a, free_a)):
        for u, v in enumerate(NEXT):
            rows = np.flatnonzero(live & ~hit & free[:, u] & free[:, v] & (side[:, u] * side[:, v] <= 0))
            hit[rows] = _segments_hit(X[rows, u], X[rows, v], side[rows, u], side[rows, v], Y[rows])
    return hit


def _folded(A, B, free_a, free_b, side_a, side_b) -> np.ndarray:
    """Whether triangles sharing an edge (K rows) lie in one plane on the same side of it."""
    rows = np.arange(len(A))
    ka, kb = free_a.argmax(axis=1), free_b.argmax(axis=1)
    c, d = A[rows, ka], B[rows, kb]
    p, q = A[rows, NEXT[ka]], A[rows, NEXT[NEXT[ka]]]
    flat = (side_a[rows, ka] == 0) & (side_b[rows, kb] == 0)
    return flat & (np.einsum("ij,ij->i", np.cross(q - p, c - p), np.cross(q - p, d - p)) > 0)


def _coplanar_overlap(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Whether the triangles A and B (K×3×3, m) of one plane overlap: no edge of either has the
    other wholly strictly outside it (separating axes; the six edge tests, at once)."""
    apart = np.zeros(len(A), bool)
    for X, Y in ((A, B), (B, A)):
        normal = np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0])
        inward = np.cross(normal[:, None], X[:, NEXT] - X)  # n × edge points into the triangle
        offset = np.einsum("kej,kevj->kev", inward, Y[:, None] - X[:, :, None])
        apart |= (offset < 0).all(axis=2).any(axis=1)
    return ~apart


def _segments_hit(p, q, side_p, side_q, tri) -> np.ndarray:
    """Whether the segments pq (K×3, m) meet the closed triangles ``tri`` (K×3×3), given the sides
    of p and q against each triangle's plane (not both strictly on one side)."""
    hit = np.zeros(len(p), bool)
    flat = (side_p == 0) & (side_q == 0)
    through = np.flatnonzero(~flat)
    corners = tri[through] - p[through, None]
    volume = np.einsum("ij,ikj->ik", q[through] - p[through], np.cross(corners, corners[:, NEXT]))
    hit[through] = (volume >= 0).all(axis=1) | (volume <= 0).all(axis=1)
    flat = np.flatnonzero(flat)
    hit[flat] = _coplanar_hit(p[flat], q[flat], tri[flat])
    return hit


def _coplanar_hit(p, q, tri) -> np.ndarray:
    """Whether the segments pq (K×3) meet the triangles ``tri`` (K×3×3) in whose planes they lie,
    by separating axes in each plane: both ends strictly outside one edge, or the whole triangle
    strictly on one side of the segment's line."""
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    inward = np.cross(normal[:, None], tri[:, NEXT] - tri)  # n × edge points into the triangle
    outside_p = np.einsum("kij,kij->ki", inward, p[:, None] - tri) < 0
    outside_q = np.einsum("kij,kij->ki", inward, q[:, None] - tri) < 0
    line = np.einsum("kj,kij->ki", np.cross(normal, q - p), tri - p[:, None])
    return ~((outside_p & outside_q).any(axis=1) | (line > 0).all(axis=1) | (line < 0).all(axis=1))


def intersecting_pairs(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Every pair of triangles that share a point, in float64.

    Takes vertices (N×3, m) and triangles (M×3 vertex indices). Returns the pairs (K×2 triangle
    indices, i < j, sorted). Triangles that share vertex indices count only where they meet away
    from what they share (a fold through a neighbour); distinct vertices at one position are not
    shared, so they touch. Coplanar triangles count where they overlap; points within ~1e-12 of
    the coordinates' size from a plane count as in it. A zero-area triangle has no plane of its
    own: it may be reported against a triangle whose plane it reaches inside their common box."""
    V, T = _checked(vertices, triangles)
    corners = V[T]
    candidates = _box_pairs(corners.min(axis=1), corners.max(axis=1))
    pairs = candidates[_intersecting(corners, _planes(corners), T, candidates)]
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


def intersections_by_body(vertices: np.ndarray, triangles: np.ndarray, bodies: np.ndarray):
    """The intersecting pairs (as :func:`intersecting_pairs`), split by the per-triangle body ids
    ``bodies`` (M,). Returns (pairs between two bodies K₁×2, pairs within one body K₂×2)."""
    V, T, B = _checked(vertices, triangles, bodies)
    pairs = intersecting_pairs(V, T)
    between = B[pairs[:, 0]] != B[pairs[:, 1]]
    return pairs[between], pairs[~between]


def smallest_distance(vertices: np.ndarray, triangles: np.ndarray, bodies: np.ndarray,
                      max_distance: float) -> tuple[float, tuple[int, int]]:
    """The smallest distance between two triangles of different bodies, in float64.

    Takes vertices (N×3, m), triangles (M×3 vertex indices), per-triangle body ids (M,) and
    ``max_distance`` (m): only pairs whose boxes lie within it are measured. Returns (distance m:
    0 where two triangles intersect, inf when no pair is near; the pair (i, j) of triangle
    indices, (-1, -1) when none)."""
    V, T, B = _checked(vertices, triangles, bodies)
    if not 0 <= max_distance < np.inf:
        raise FrepdInputError(f"max_distance must be a finite distance ≥ 0 in m, not {max_distance}.")
    corners = V[T]
    lo, hi, planes = corners.min(axis=1), corners.max(axis=1), _planes(corners)
    pairs = _box_pairs(lo - max_distance / 2, hi + max_distance / 2)
    pairs = pairs[B[pairs[:, 0]] != B[pairs[:, 1]]]
    gap = np.maximum(lo[pairs[:, 1]] - hi[pairs[:, 0]], lo[pairs[:, 0]] - hi[pairs[:, 1]]).max(axis=1)
    order = np.argsort(gap)
    pairs, gap = pairs[order], gap[order]
    best, where = np.inf, (-1, -1)
    for s in range(0, len(pairs), DISTANCE_BATCH):
        # the boxes' gap bounds a pair's distance from below: pairs at or past the best cannot beat it
        batch = pairs[s : s + DISTANCE_BATCH][gap[s : s + DISTANCE_BATCH] < best]
        if len(batch) == 0:
            break
        distance = _triangle_distances(corners[batch[:, 0]], corners[batch[:, 1]])
        distance[_intersecting(corners, planes, T, batch)] = 0.0
        k = int(np.argmin(distance))
        if distance[k] < best:
            best, where = float(distance[k]), (int(batch[k, 0]), int(batch[k, 1]))
    return best, where


def _triangle_distances(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Distances (K,) m between the triangles A and B (K×3×3, m) where they do not intersect: the
    least of their 6 corner–face, 18 corner–edge and 9 edge–edge (interior) distances."""
    best = np.full(len(A), np.inf)
    for X, Y in ((A, B), (B, A)):
        for k in range(3):
            best = np.minimum(best, _point_face(X[:, k], Y))
            for e in range(3):
                best = np.minimum(best, _point_segment(X[:, k], Y[:, e], Y[:, NEXT[e]]))
    for u in range(3):
        for v in range(3):
            best = np.minimum(best, _segment_interiors(A[:, u], A[:, NEXT[u]], B[:, v], B[:, NEXT[v]]))
    return best


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def _point_face(x: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Distances (K,) m from the points x (K×3) to the triangles Y (K×3×3), inf where x does not
    project inside."""
    n = np.cross(Y[:, 1] - Y[:, 0], Y[:, 2] - Y[:, 0])
    area = np.linalg.norm(n, axis=1)
    inside = (np.einsum("kij,kj->ki", np.cross(Y[:, NEXT] - Y, x[:, None] - Y), n) >= 0).all(axis=1) & (area > 0)
    return np.where(inside, np.abs(_dot(x - Y[:, 0], n)) / np.where(inside, area, 1.0), np.inf)


def _point_segment(x: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Distances (K,) m from the points x to the segments pq (K×3 each)."""
    d = q - p
    t = np.clip(_dot(x - p, d) / np.maximum(_dot(d, d), 1e-300), 0.0, 1.0)
    return np.linalg.norm(x - p - t[:, None] * d, axis=1)


def _segment_interiors(p1, q1, p2, q2) -> np.ndarray:
    """Distances (K,) m between the segments p1q1 and p2q2 (K×3 each) where their closest points
    lie inside both, inf elsewhere (where rounding misplaces them, the distance of a real pair of
    points: never too small)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, b, c, f = _dot(d1, d1), _dot(d2, d2), _dot(d1, d2), _dot(d1, r), _dot(d2, r)
    denom = a * e - b * b
    valid = denom > 0
    denom = np.where(valid, denom, 1.0)
    s, t = (b * f - c * e) / denom, (a * f - b * c) / denom
    valid &= (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
    return np.where(valid, np.linalg.norm(r + s[:, None] * d1 - t[:, None] * d2, axis=1), np.inf)


def first_intersection(vertices: np.ndarray, triangles: np.ndarray, bodies: np.ndarray,
                       names: list[str]) -> tuple[str, str, np.ndarray] | None:
    """The first intersection of a scene's start state, for refusing it.

    Takes vertices (N×3, m), triangles (M×3 vertex indices), per-triangle body ids (M,) indexing
    ``names``. Returns (name_a, name_b, a point (3,) m where they meet) for the first intersecting
    triangle pair (name_a == name_b: a self-intersection); else, for a body lying inside another
    closed one, (inner name, outer name, the inner body's vertex tested); else None."""
    V, T, B = _checked(vertices, triangles, bodies)
    if len(B) and len(names) <= B.max():
        raise FrepdInputError(f"The bodies name body {B.max()}, but only {len(names)} names are given.")
    pairs = intersecting_pairs(V, T)
    if len(pairs):
        i, j = pairs[0]
        return names[B[i]], names[B[j]], _meeting_point(V, T, i, j)
    return _nested(V, T, B, names)


def _meeting_point(V: np.ndarray, T: np.ndarray, i: int, j: int) -> np.ndarray:
    """A point (3,) m where the intersecting triangles i and j meet away from what they share."""
    corners = V[T[[i, j]]]
    shared = T[i][:, None] == T[j][None, :]
    free = (~shared.any(axis=1), ~shared.any(axis=0))
    # (segment start, end, which of the two triangles it is tested against)
    segments = [(corners[s, u], corners[s, v], 1 - s) for s in (0, 1) for u, v in enumerate(NEXT)
                if free[s][u] and free[s][v]]
    if shared.sum() == 2:  # a fold: from the middle of the shared edge towards the first one's free corner
        k = int(free[0].argmax())
        segments.append(((corners[0, NEXT[k]] + corners[0, NEXT[NEXT[k]]]) / 2, corners[0, k], 1))
    normal, length, reach = _planes(corners)
    for p, q, k in segments:
        tri, ends = corners[k], np.stack([p, q])[None]
        side = _plane_sides(tri[None, 0], normal[None, k], reach.max(keepdims=True) * length[k], ends)[0]
        if side[0] * side[1] > 0 or not _segments_hit(p[None], q[None], side[:1], side[1:], tri[None])[0]:
            continue
        if not side.any():
            return _coplanar_middle(p, q, tri)
        sp, sq = normal[k] @ (p - tri[0]), normal[k] @ (q - tri[0])
        return p + np.clip(sp / (sp - sq), 0.0, 1.0) * (q - p) if sp != sq else p
    return corners[0].mean(axis=0)


def _coplanar_middle(p: np.ndarray, q: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """The middle (3,) m of the part of segment pq inside the triangle ``tri`` of its plane."""
    normal = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    lo, hi = 0.0, 1.0
    for k, n in enumerate(NEXT):
        inward = np.cross(normal, tri[n] - tri[k])
        g0, g1 = inward @ (p - tri[k]), inward @ (q - p)
        if g1 > 0:
            lo = max(lo, -g0 / g1)
        elif g1 < 0:
            hi = min(hi, -g0 / g1)
    return p + np.clip((lo + hi) / 2, 0.0, 1.0) * (q - p)


def _nested(V: np.ndarray, T: np.ndarray, B: np.ndarray, names: list[str]):
    """(inner name, outer name, vertex (3,) m) for the first body whose first vertex lies inside
    another closed body (generalized winding number over one half), or None."""
    corners = V[T]
    ids = np.unique(B)
    members = {b: np.flatnonzero(B == b) for b in ids}
    closed = [b for b in ids if _is_closed(T[members[b]])]
    boxes = {b: (corners[members[b]].min(axis=(0, 1)), corners[members[b]].max(axis=(0, 1))) for b in closed}
    for inner in ids:
        x = V[T[members[inner][0], 0]]
        for outer in closed:
            if outer == inner or (x < boxes[outer][0]).any() or (x > boxes[outer][1]).any():
                continue
            if abs(_winding_number(x, corners[members[outer]])) > 0.5:
                return names[inner], names[outer], x
    return None


def _is_closed(T: np.ndarray) -> bool:
    """Whether every edge of the triangles T (M×3) belongs to exactly two of them."""
    edges = np.sort(np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]]), axis=1)
    return bool((np.unique(edges, axis=0, return_counts=True)[1] == 2).all())


def _winding_number(x: np.ndarray, corners: np.ndarray) -> float:
    """The generalized winding number of the triangles ``corners`` (M×3×3, m) around x (3,):
    ±1 inside a closed surface, 0 outside (van Oosterom–Strackee solid angles)."""
    a, b, c = (corners - x).transpose(1, 0, 2)
    la, lb, lc = (np.linalg.norm(v, axis=1) for v in (a, b, c))
    det = _dot(a, np.cross(b, c))
    den = la * lb * lc + _dot(a, b) * lc + _dot(b, c) * la + _dot(c, a) * lb
    return float(np.arctan2(det, den).sum() / (2 * np.pi))
