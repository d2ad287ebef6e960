"""Vertex and element orders with memory locality, for tetrahedral and triangle meshes.

The local step gathers the 3–4 vertices of each element and the global step gathers the
slots and matrix neighbours of each vertex; both run faster when elements that are neighbours
in the mesh are neighbours in memory. Two orders of the vertices:

* ``"morton"``: the Z-order curve of the vertex positions (21 bits per axis), which keeps
  vertices that are close in space close in memory;
* ``"rcm"``: reverse Cuthill–McKee on the vertex adjacency graph (scipy), which minimises
  the bandwidth of the system matrix.

Elements are then sorted by the Morton code of their centroids (or by their smallest new
vertex index, for RCM), so consecutive elements share vertices.

``ModelBuilder.finalize(vertex_order=...)`` applies this to every model: ``order =
vertex_order(X, [tets, triangles, hinges])``, ``rank = inverse_permutation(order)``; the
device holds ``X[order]``, masses ``[order]``, every element and pin/attachment index through
``rank[...]`` (elements re-sorted with :func:`element_order`), and the Model, State and
Control map positions back to the user's order with ``q[rank]`` (see ``frepd.physics.model.Model``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from frepd.errors import FrepdInputError

METHODS = ("morton", "rcm")
MORTON_BITS = 21  # 3 × 21 = 63 bits of one uint64 code


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """Insert two zero bits between consecutive bits of 21-bit integers (uint64)."""
    v = v.astype(np.uint64) & np.uint64(0x1FFFFF)
    for shift, mask in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                        (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):
        v = (v | (v << np.uint64(shift))) & np.uint64(mask)
    return v


def morton_codes(points: np.ndarray) -> np.ndarray:
    """Z-order codes (uint64) of points (N×3) quantised on their bounding box."""
    p = np.asarray(points, dtype=np.float64)
    lo, hi = p.min(axis=0), p.max(axis=0)
    scale = (2**MORTON_BITS - 1) / np.maximum(hi - lo, 1e-300)
    cells = np.clip(((p - lo) * scale).astype(np.int64), 0, 2**MORTON_BITS - 1)
    return _spread_bits(cells[:, 0]) | (_spread_bits(cells[:, 1]) << np.uint64(1)) | (
        _spread_bits(cells[:, 2]) << np.uint64(2))


def _adjacency(vertex_count: int, elements: Sequence[np.ndarray]):
    import scipy.sparse as sp

    rows, cols = [], []
    for e in elements:
        e = np.asarray(e, dtype=np.int64)
        k = e.shape[1]
        rows.append(np.repeat(e, k, axis=1).reshape(-1))
        cols.append(np.tile(e, (1, k)).reshape(-1))
    rows = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    cols = np.concatenate(cols) if cols else np.zeros(0, np.int64)
    return sp.csr_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(vertex_count, vertex_count))


def vertex_order(vertices: np.ndarray, elements: Sequence[np.ndarray] = (), method: str = "morton") -> np.ndarray:
    """Permutation of the vertices (N×3, m) of a mesh: new vertex i is old vertex ``order[i]``.

    ``elements`` are the mesh's element arrays (M×k each: tets, triangles, hinges, ...); RCM
    orders the graph they connect, Morton needs only the positions."""
    if method not in METHODS:
        raise FrepdInputError(f"unknown vertex order '{method}'; choose one of {', '.join(METHODS)}")
    if method == "morton":
        return np.argsort(morton_codes(vertices), kind="stable")
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    return np.asarray(reverse_cuthill_mckee(_adjacency(len(vertices), elements), symmetric_mode=True),
                      dtype=np.int64)


def element_order(vertices: np.ndarray, elements: np.ndarray, method: str = "morton") -> np.ndarray:
    """Permutation of ``elements`` (M×k, indexing ``vertices`` already in ``method`` order) that
    follows the vertex order: by the Morton code of the centroids, or (RCM) by the smallest
    vertex index. New element e is old element ``order[e]``."""
    E = np.asarray(elements, dtype=np.int64)
    if len(E) == 0:
        return np.zeros(0, dtype=np.int64)
    key = morton_codes(np.asarray(vertices)[E].mean(axis=1)) if method == "morton" else E.min(axis=1)
    return np.argsort(key, kind="stable")


def inverse_permutation(order: np.ndarray) -> np.ndarray:
    """``rank`` with ``rank[order[i]] = i``: where each old index went."""
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    return rank


def reorder_mesh(vertices: np.ndarray, elements: np.ndarray, method: str = "morton"):
    """The mesh with vertices in ``method`` order and elements sorted to follow them.

    Takes vertices (N×3, m) and elements (M×k). Returns (new vertices N×3, new elements M×k
    indexing the new vertices, ``order`` with new vertex i = old vertex ``order[i]``,
    ``element_order`` with new element e = old element ``element_order[e]``). Each element keeps
    its vertex sequence (so its orientation). Results of a model built on the new mesh map
    back with ``positions_new[inverse_permutation(order)]``."""
    X = np.asarray(vertices, dtype=np.float64)
    E = np.asarray(elements, dtype=np.int64)
    order = vertex_order(X, [E], method)
    renamed = inverse_permutation(order)[E]
    elements_order = element_order(X[order], renamed, method)
    return X[order], renamed[elements_order], order, elements_order
