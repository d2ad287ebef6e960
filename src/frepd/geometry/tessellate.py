"""Tessellation of the deformed free-form surface at level L: L² sub-triangles per patch,
shared edge and corner samples stored once, so a closed base mesh gives a watertight mesh."""

from __future__ import annotations

import numpy as np
import warp as wp

from frepd.errors import FrepdInputError
from frepd.geometry.field import PatchField


def sample_layout(triangles: np.ndarray, level: int):
    """Unique samples and sub-triangles of a level-L tessellation.

    Returns (sample_patch S, sample_bary S×3, sample_interior S, faces (P·L²)×3). Corner
    samples are the base vertices; each edge's L-1 inner samples are shared by its patches."""
    L = level
    P = len(triangles)
    n_vertices = int(triangles.max()) + 1
    patch, bary, interior = [], [], []
    vertex_sample = np.full(n_vertices, -1, dtype=np.int64)
    edge_samples: dict[tuple[int, int], np.ndarray] = {}
    grid_ids = {}
    # lattice points (i, j) with i + j <= L: barycentric (1 - (i+j)/L, i/L, j/L)
    lattice = [(i, j) for j in range(L + 1) for i in range(L + 1 - j)]
    faces = np.empty((P * L * L, 3), dtype=np.int64)

    def add(p, b, inner):
        patch.append(p)
        bary.append(b)
        interior.append(inner)
        return len(patch) - 1

    for p, tri in enumerate(triangles):
        ids = {}
        for i, j in lattice:
            k = L - i - j
            b = (k / L, i / L, j / L)
            corner = [c for c, w in enumerate((k, i, j)) if w == L]
            if corner:
                v = int(tri[corner[0]])
                if vertex_sample[v] < 0:
                    vertex_sample[v] = add(p, b, 0)
                ids[i, j] = vertex_sample[v]
                continue
            zero = [c for c, w in enumerate((k, i, j)) if w == 0]
            if zero:
                # on the edge opposite corner zero[0]: between corners a, b with weights wa, wb
                a, c = [m for m in range(3) if m != zero[0]]
                va, vc = int(tri[a]), int(tri[c])
                wc = (k, i, j)[c]
                key = (min(va, vc), max(va, vc))
                if key not in edge_samples:
                    edge_samples[key] = np.full(L - 1, -1, dtype=np.int64)
                # position along the edge from the smaller vertex index, in steps of 1/L
                step = wc if va == key[0] else L - wc
                slot = edge_samples[key]
                if slot[step - 1] < 0:
                    slot[step - 1] = add(p, b, 0)
                ids[i, j] = slot[step - 1]
                continue
            ids[i, j] = add(p, b, 1)
        grid_ids[p] = ids
        f = p * L * L
        for j in range(L):
            for i in range(L - j):
                faces[f] = (ids[i, j], ids[i + 1, j], ids[i, j + 1])
                f += 1
                if i + j < L - 1:
                    faces[f] = (ids[i + 1, j], ids[i + 1, j + 1], ids[i, j + 1])
                    f += 1
    return np.asarray(patch), np.asarray(bary), np.asarray(interior), faces


class Tessellator:
    """Tessellates a PatchField at ``level``; the layout is built once, positions per frame."""

    def __init__(self, field: PatchField, level: int):
        if not isinstance(level, int) or not 1 <= level <= 64:
            raise FrepdInputError(f"tessellation level must be an integer in [1, 64], got {level!r}")
        self.field = field
        self.level = level
        patch, bary, interior, self.faces = sample_layout(field.obj.triangles, level)
        t, dev = field.types, field.device
        self.sample_patch = wp.array(patch.astype(np.int32), dtype=wp.int32, device=dev)
        self.sample_bary = wp.array(bary, dtype=t.Vec3, device=dev)
        self.sample_interior = wp.array(interior.astype(np.int32), dtype=wp.int32, device=dev)
        self.positions = wp.zeros(len(patch), dtype=t.Vec3, device=dev)
        self.normals = wp.zeros(len(patch), dtype=t.Vec3, device=dev)

    def run(self) -> None:
        """Tessellate the surface under the field's current frames (device arrays)."""
        f = self.field
        wp.launch(f.k.tessellate, len(self.positions), device=f.device,
                  inputs=[self.sample_patch, self.sample_bary, self.sample_interior, f.rest, f.triangles,
                          f.normals, f.heights, f.offsets, *f.field_arrays,
                          f.frame_origin, f.frame_gradient, f.frame_inverse],
                  outputs=[self.positions, self.normals])

    def mesh(self, q: np.ndarray | wp.array | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices V×3, faces F×3, normals V×3) of the surface deformed to positions q (rest if None)."""
        if q is not None:
            self.field.update_frames(q)
        self.run()
        return (self.positions.numpy().astype(np.float64), self.faces,
                self.normals.numpy().astype(np.float64))
