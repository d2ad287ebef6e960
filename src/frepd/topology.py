"""Mesh topology and rest geometry of tetrahedra and triangles, on plain numpy arrays.

Low level on purpose: it imports only numpy and :mod:`frepd.errors`, so that the physics
builder, the geometry generators and the mesh loaders can all share it without import cycles."""

from __future__ import annotations

import numpy as np

from frepd.errors import FrepdInputError

DEGENERATE_VOLUME = 1e-14  # a tetrahedron's volume relative to its longest edge cubed
DEGENERATE_AREA = 1e-12  # a triangle's doubled area relative to its longest edge squared


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """Faces (F×3) used by exactly one tetrahedron of ``tets`` (M×4), wound outwards when the
    tetrahedra are positively oriented."""
    faces = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]])
    key = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces[counts[inverse.reshape(-1)] == 1]


def tet_rest_frames(X: np.ndarray, tets: np.ndarray, name: str = "tetrahedron"):
    """Positive winding, rest volumes and Dm⁻¹ of tetrahedra; degenerate elements are refused
    with their index.

    Takes vertices X (N×3, m) and tets (M×4). Returns (tets with positive orientation,
    volumes (M,) m³, Dm⁻¹ (M,3,3) 1/m, number of elements whose winding was flipped)."""
    tets = tets.copy()
    Dm = np.stack([X[tets[:, k]] - X[tets[:, 0]] for k in (1, 2, 3)], axis=2)
    det = np.linalg.det(Dm)
    flipped = det < 0
    tets[flipped, 1], tets[flipped, 2] = tets[flipped, 2].copy(), tets[flipped, 1].copy()
    Dm[flipped] = Dm[flipped][:, :, [1, 0, 2]]
    volume = np.abs(det) / 6.0
    edge = np.max(np.linalg.norm(Dm, axis=1), axis=1)
    bad = np.flatnonzero(volume <= DEGENERATE_VOLUME * np.maximum(edge, 1e-300) ** 3)
    if bad.size:
        raise FrepdInputError(
            f"{name} {int(bad[0])} (vertices {tets[bad[0]].tolist()}) has zero volume; "
            "remove degenerate elements or re-mesh"
        )
    return tets, volume, np.linalg.inv(Dm), int(flipped.sum())


def degenerate_triangles(X: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Indices of triangles with (numerically) zero area: repeated vertices or collinear ones."""
    P = X[tris]
    twice_area = np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1)
    longest = np.max(np.linalg.norm(P - np.roll(P, 1, axis=1), axis=2), axis=1)
    return np.flatnonzero(twice_area <= DEGENERATE_AREA * np.maximum(longest, 1e-300) ** 2)


def duplicate_faces(tris: np.ndarray) -> np.ndarray:
    """(K×2) pairs (first, repeat) of triangles over the same three vertices, in any order."""
    key = np.sort(tris, axis=1)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    first_of = first[inverse.reshape(-1)]
    repeats = np.flatnonzero(first_of != np.arange(len(tris)))
    return np.stack([first_of[repeats], repeats], axis=1)


def edge_face_counts(tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges (E×2, sorted vertex pairs) and how many triangles use each (E,)."""
    edges = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    return np.unique(edges, axis=0, return_counts=True)


def non_manifold_edges(tris: np.ndarray) -> np.ndarray:
    """Edges (K×2) shared by more than two triangles."""
    edges, counts = edge_face_counts(tris)
    return edges[counts > 2]


def open_edges(tris: np.ndarray) -> np.ndarray:
    """Edges (K×2) used by exactly one triangle: the border of an open surface."""
    edges, counts = edge_face_counts(tris)
    return edges[counts == 1]


def inconsistent_edges(tris: np.ndarray) -> np.ndarray:
    """Edges (K×2) that two triangles traverse in the same direction (their windings disagree)."""
    directed = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    _, counts = np.unique(directed, axis=0, return_counts=True)
    repeated = np.unique(directed, axis=0)[counts > 1]
    return np.sort(repeated, axis=1)


def faces_of_edge(tris: np.ndarray, edge) -> np.ndarray:
    """Indices of the triangles that contain both vertices of ``edge``."""
    a, b = int(edge[0]), int(edge[1])
    return np.flatnonzero((tris == a).any(axis=1) & (tris == b).any(axis=1))


def signed_volume(X: np.ndarray, tris: np.ndarray) -> float:
    """Volume (m³) enclosed by a closed triangle surface, positive when wound outwards."""
    P = X[tris]
    return float(np.einsum("ij,ij->i", P[:, 0], np.cross(P[:, 1], P[:, 2])).sum() / 6.0)


def face_apex(triangles: np.ndarray, tets: np.ndarray, name: str) -> np.ndarray:
    """For each boundary triangle (P×3) the fourth vertex of the one tetrahedron of ``tets``
    (M×4) that has it as a face (P,); a triangle that is no face, or the face of two
    tetrahedra, is refused by index."""
    faces = np.sort(np.concatenate([np.delete(tets, k, axis=1) for k in range(4)]), axis=1)
    opposite = np.concatenate([tets[:, k] for k in range(4)])
    wanted = np.sort(triangles, axis=1)
    # one numbering of the tets' faces and the triangles: equal ids are the same vertex triple
    _, ids = np.unique(np.concatenate([faces, wanted]), axis=0, return_inverse=True)
    ids = ids.reshape(-1)
    face_ids, wanted_ids = ids[:len(faces)], ids[len(faces):]
    owners = np.bincount(face_ids, minlength=ids.max() + 1)
    apex_of_id = np.full(len(owners), -1, dtype=np.int64)
    apex_of_id[face_ids] = opposite
    found = owners[wanted_ids] == 1
    if not found.all():
        p = int(np.flatnonzero(~found)[0])
        raise FrepdInputError(f"{name}: patch {p} (vertices {triangles[p].tolist()}) is not the face of exactly one "
                              "tetrahedron; the tetrahedralization must keep every boundary face")
    return apex_of_id[wanted_ids]
