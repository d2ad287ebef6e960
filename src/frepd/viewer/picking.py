"""Picking: where a pointer ray first meets a triangle mesh."""

from __future__ import annotations

import numpy as np


def ray_mesh_hit(origin, direction, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray | None:
    """First intersection (3,) of the ray ``origin + t·direction`` (t > 0) with the triangles
    ``faces`` (F×3) of ``vertices`` (V×3), both sides counted; None when the ray misses."""
    hit = first_hit(origin, direction, vertices, faces)
    return None if hit is None else hit[0]


def first_hit(origin, direction, vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int] | None:
    """(point (3,), face index) of the first intersection of the ray ``origin + t·direction``
    (t > 0) with the triangles ``faces`` (F×3) of ``vertices`` (V×3), both sides counted; None
    when the ray misses."""
    o = np.asarray(origin, np.float64)
    d = np.asarray(direction, np.float64)
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    e1, e2 = b - a, c - a
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = o - a
    u = np.einsum("ij,ij->i", s, p) * inv
    qv = np.cross(s, e1)
    v = (qv @ d) * inv
    t = np.einsum("ij,ij->i", e2, qv) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    if not hit.any():
        return None
    face = int(np.flatnonzero(hit)[np.argmin(t[hit])])
    return o + float(t[face]) * d, face
