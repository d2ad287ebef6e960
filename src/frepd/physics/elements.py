"""Rest-shape quantities of the elements the builder makes constraints of: the PD coefficients of
tetrahedra, the 2-D rest frames of triangles, and the hinges of a triangle mesh with their
bending coefficients."""

from __future__ import annotations

import numpy as np

from frepd.errors import FrepdInputError
from frepd.topology import degenerate_triangles


def tet_coefficients(dm_inv: np.ndarray) -> np.ndarray:
    """c_j of G = Σ_j x_j c_jᵀ for a tetrahedron: rows of Dm⁻¹, c_0 = -Σ rows. (M,4,3)."""
    c = np.empty((len(dm_inv), 4, 3))
    c[:, 1:] = dm_inv
    c[:, 0] = -dm_inv.sum(axis=1)
    return c


def triangle_rest_frames(X: np.ndarray, tris: np.ndarray):
    """Areas (M,) m² and Dm⁻¹ (M,2,2) of triangles in their own 2-D rest frames."""
    e1 = X[tris[:, 1]] - X[tris[:, 0]]
    e2 = X[tris[:, 2]] - X[tris[:, 0]]
    n = np.cross(e1, e2)
    area = 0.5 * np.linalg.norm(n, axis=1)
    bad = degenerate_triangles(X, tris)
    if bad.size:
        raise FrepdInputError(
            f"triangle {int(bad[0])} (vertices {tris[bad[0]].tolist()}) has zero area; remove degenerate faces"
        )
    u = e1 / np.linalg.norm(e1, axis=1, keepdims=True)
    w = np.cross(n / (2 * area[:, None]), u)
    Dm = np.stack(
        [np.stack([(e1 * u).sum(1), (e2 * u).sum(1)], 1), np.stack([(e1 * w).sum(1), (e2 * w).sum(1)], 1)], 1
    )
    return area, np.linalg.inv(Dm)


def _cot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a * b).sum(1) / np.maximum(np.linalg.norm(np.cross(a, b), axis=1), 1e-300)


def hinges_of(tris: np.ndarray) -> np.ndarray:
    """Interior edges as hinges (e0, e1, opposite in face A, opposite in face B), (H,4)."""
    edges = {}
    hinges = []
    for f, tri in enumerate(tris):
        for k in range(3):
            a, b, o = int(tri[k]), int(tri[(k + 1) % 3]), int(tri[(k + 2) % 3])
            key = (min(a, b), max(a, b))
            if key in edges:
                other_face, other_opposite = edges.pop(key)
                hinges.append((a, b, o, other_opposite))
            else:
                edges[key] = (f, o)
    return np.asarray(hinges, dtype=np.int64).reshape(-1, 4)


def hinge_coefficients(X: np.ndarray, hinges: np.ndarray):
    """Bergou et al. 2006 cotangent weights K (H,4) of the hinge curvature vector Σ K_j x_j,
    and the hinge's two triangle areas summed (H,)."""
    x0, x1, x2, x3 = (X[hinges[:, k]] for k in range(4))
    e0, e1, e2, e3, e4 = x1 - x0, x2 - x0, x3 - x0, x2 - x1, x3 - x1
    c01, c02, c03, c04 = _cot(e0, e1), _cot(e0, e2), _cot(-e0, e3), _cot(-e0, e4)
    K = np.stack([c03 + c04, c01 + c02, -c01 - c03, -c02 - c04], axis=1)
    areas = 0.5 * (np.linalg.norm(np.cross(e0, e1), axis=1) + np.linalg.norm(np.cross(e0, e2), axis=1))
    return K, areas
