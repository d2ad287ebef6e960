"""Checks of mesh arrays at the input boundary: every problem becomes one FrepdInputError
sentence naming the mesh, the vertex, face or edge, and what to do."""

from __future__ import annotations

import numpy as np

from frepd.errors import FrepdInputError
from frepd.topology import (
    degenerate_triangles,
    duplicate_faces,
    faces_of_edge,
    inconsistent_edges,
    non_manifold_edges,
    open_edges,
    signed_volume,
)

MAX_COORDINATE = 1e6  # m: beyond this float32 kernels lose millimetres; a unit mix-up in practice
MIN_EXTENT = 1e-6  # m: an object smaller than a micrometre is a unit mix-up too
MERGE_DIGITS = 9  # vertices closer than 1e-9 of the object's size are one vertex


def check_vertices(V: np.ndarray, name: str) -> np.ndarray:
    """Vertices (N×3, m) as float64: finite, within ±MAX_COORDINATE and not all at one point."""
    V = np.asarray(V, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 3 or len(V) == 0:
        raise FrepdInputError(f"'{name}' has no vertices of three coordinates (got shape {V.shape}); "
                              "give a triangle or tetrahedral mesh")
    bad = np.flatnonzero(~np.isfinite(V).all(axis=1))
    if bad.size:
        raise FrepdInputError(f"'{name}' vertex {int(bad[0])} has a NaN or inf coordinate ({V[bad[0]].tolist()}); "
                              "fix or remove that vertex")
    far = np.flatnonzero(np.abs(V).max(axis=1) > MAX_COORDINATE)
    if far.size:
        raise FrepdInputError(f"'{name}' vertex {int(far[0])} lies {np.abs(V[far[0]]).max():.3g} m from the origin, "
                              f"beyond {MAX_COORDINATE:g} m; rescale the mesh to metres")
    extent = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    if extent < MIN_EXTENT:
        raise FrepdInputError(f"'{name}' is {extent:.3g} m across, smaller than {MIN_EXTENT:g} m; "
                              "rescale the mesh to metres")
    return V


def check_indices(elements: np.ndarray, count: int, name: str, element: str, width: int) -> np.ndarray:
    """Element rows (M×width) as int64, each index in [0, count); refuses the first bad row by index."""
    E = np.asarray(elements)
    if E.ndim != 2 or E.shape[1] != width or (E.size and not np.issubdtype(E.dtype, np.integer)):
        raise FrepdInputError(f"'{name}' {element}s must be rows of {width} vertex indices, got shape {E.shape}")
    E = E.astype(np.int64)
    bad = np.flatnonzero(((E < 0) | (E >= count)).any(axis=1))
    if bad.size:
        row = E[bad[0]]
        index = int(row[(row < 0) | (row >= count)][0])
        raise FrepdInputError(f"'{name}' {element} {int(bad[0])} refers to vertex {index}, outside [0, {count}); "
                              "fix the mesh's indices")
    return E


def merge_vertices(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices at the same position (to MERGE_DIGITS of the object's size) made one, unused ones
    removed; faces keep their order. Texture and normal seams of OBJ files open a closed
    surface without this."""
    scale = max(float(np.abs(V).max()), MIN_EXTENT)
    _, first, inverse = np.unique(np.round(V / scale, MERGE_DIGITS), axis=0, return_index=True,
                                  return_inverse=True)
    F = inverse.reshape(-1)[F]
    used = np.unique(F)
    remap = np.full(len(first), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return V[first[used]], remap[F]


def check_surface(V: np.ndarray, F: np.ndarray, name: str, merge: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """A triangle surface fit to be a shell or to bound a solid: finite vertices, indices in
    range, vertices merged by position (``merge``; off where the vertex order must stay), no
    degenerate or duplicate faces, no edge of more than two faces. Returns (V N×3 float64 m,
    F M×3 int64) with the faces in their given order."""
    V = check_vertices(V, name)
    F = check_indices(F, len(V), name, "face", 3)
    if len(F) == 0:
        raise FrepdInputError(f"'{name}' holds no triangles; give a triangle surface mesh")
    if merge:
        V, F = merge_vertices(V, F)
    bad = degenerate_triangles(V, F)
    if bad.size:
        raise FrepdInputError(f"'{name}' face {int(bad[0])} (vertices {F[bad[0]].tolist()}) has zero area; "
                              "remove degenerate faces")
    pairs = duplicate_faces(F)
    if len(pairs):
        first, repeat = (int(i) for i in pairs[0])
        raise FrepdInputError(f"'{name}' faces {first} and {repeat} use the same three vertices; "
                              "remove the duplicate face")
    edges = non_manifold_edges(F)
    if len(edges):
        faces = faces_of_edge(F, edges[0]).tolist()
        raise FrepdInputError(f"'{name}' edge ({int(edges[0][0])}, {int(edges[0][1])}) is shared by {len(faces)} faces "
                              f"{faces}, so the surface is non-manifold; split or remove the extra faces")
    return V, F


def check_closed(V: np.ndarray, F: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    """A checked surface (see :func:`check_surface`) that bounds a solid: every edge in two faces,
    consistent winding. Returns (V, F wound outwards)."""
    edges = open_edges(F)
    if len(edges):
        face = int(faces_of_edge(F, edges[0])[0])
        raise FrepdInputError(f"surface '{name}' is open (edge ({int(edges[0][0])}, {int(edges[0][1])}) of face {face} "
                              f"has no neighbour, {len(edges)} such edges), so it bounds no solid; close it or "
                              "simulate it as a shell (--shell)")
    edges = inconsistent_edges(F)
    if len(edges):
        faces = faces_of_edge(F, edges[0]).tolist()
        raise FrepdInputError(f"surface '{name}' faces {faces} are wound in opposite directions; "
                              "make the winding consistent")
    if signed_volume(V, F) < 0:
        F = F[:, ::-1].copy()
    return V, F


def _segments_cross_triangles(P0, P1, A, B, C, tolerance: float) -> np.ndarray:
    """Möller–Trumbore for K segment/triangle pairs: True where segment P0→P1 meets triangle
    ABC, touching within ``tolerance`` (of the edge and the triangle) included."""
    d, e1, e2 = P1 - P0, B - A, C - A
    h = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(det) > 1e-300
    f = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = P0 - A
    u = f * np.einsum("ij,ij->i", s, h)
    q = np.cross(s, e1)
    v = f * np.einsum("ij,ij->i", d, q)
    t = f * np.einsum("ij,ij->i", e2, q)
    lo, hi = -tolerance, 1.0 + tolerance
    return ok & (u >= lo) & (v >= lo) & (u + v <= hi) & (t >= lo) & (t <= hi)


def self_intersection(V: np.ndarray, F: np.ndarray, block: int = 2048) -> tuple[int, int] | None:
    """A pair of faces (i, j) that share no vertex and cross each other, or None.

    Broad phase: sweep over the faces' bounding boxes along the longest axis, then overlap in all three;
    narrow phase: an edge of one face meets the other (Möller–Trumbore), touching included
    (a vertex on a face it does not belong to breaks a TetGen surface as much as a crossing).
    Coplanar overlaps are not reported."""
    P = V[F]
    lo, hi = P.min(axis=1), P.max(axis=1)
    axis = int(np.argmax(V.max(axis=0) - V.min(axis=0)))  # sweep along the longest side: fewest overlaps
    order = np.argsort(lo[:, axis], kind="stable")
    ends = np.searchsorted(lo[order, axis], hi[order, axis], side="right")  # faces starting before this one ends
    tolerance = 1e-9
    for start in range(0, len(F), block):
        rows = np.arange(start, min(start + block, len(F)))
        counts = ends[rows] - rows - 1
        if counts.sum() == 0:
            continue
        a_sorted = np.repeat(rows, counts)
        offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        b_sorted = a_sorted + 1 + offsets
        a, b = order[a_sorted], order[b_sorted]
        keep = ((lo[a] <= hi[b]) & (lo[b] <= hi[a])).all(axis=1)
        a, b = a[keep], b[keep]
        shares = (F[a][:, :, None] == F[b][:, None, :]).any(axis=(1, 2))
        a, b = a[~shares], b[~shares]
        if a.size == 0:
            continue
        hit = np.zeros(len(a), dtype=bool)
        for first, second in ((a, b), (b, a)):
            T = P[second]
            for k in range(3):
                hit |= _segments_cross_triangles(P[first, k], P[first, (k + 1) % 3], T[:, 0], T[:, 1], T[:, 2],
                                                 tolerance)
        if hit.any():
            i = int(np.flatnonzero(hit)[0])
            return tuple(sorted((int(a[i]), int(b[i]))))
    return None


def check_no_self_intersection(V: np.ndarray, F: np.ndarray, name: str) -> None:
    """Refuse a closed surface whose faces cross, naming a pair: TetGen cannot mesh it."""
    pair = self_intersection(V, F)
    if pair is not None:
        raise FrepdInputError(f"surface '{name}' intersects itself (faces {pair[0]} and {pair[1]} cross or touch), "
                              "so TetGen cannot fill it; repair the surface, or use the fTetWild mesher "
                              "(--mesher ftetwild, pip install 'frepd[ftetwild]'), which remeshes it")
