"""The affine coarse-space correction of the Jacobi-type global steps (kernels/coarse.py): per
connected object, the iterate moves by the Galerkin solution of the global step over the object's
12 affine modes, which Jacobi-type iterations converge only over many element rings."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import warp as wp

from frepd.physics.model import Model
from frepd.precision import kernel_module
from frepd.solvers.pd.launches import RecordedLaunches


class CoarseCorrection:
    """The coarse space of ``model`` (objects = connected components of K, weights from the rest
    shape), rebuilt when ``model.version`` changes, and :meth:`apply`, a few launches."""

    def __init__(self, model: Model, launches: RecordedLaunches):
        self.model = model
        self.launches = launches
        self.kernels = kernel_module("coarse", model.precision)
        self._version: int | None = None

    def prepare(self) -> None:
        """(Re)build the coarse space and its buffers if the model changed (outside any capture)."""
        m, k = self.model, self.kernels
        if self._version == m.version:
            return
        n = m.particle_count
        objects, object_of = csgraph.connected_components(m.stiffness_matrix + sp.eye(n), directed=False)
        x = m.rest_positions.astype(np.float64)
        weight = np.maximum(m.masses, 0.0) + 1e-30  # pinned vertices may carry no mass
        centres = np.stack([np.bincount(object_of, weight * x[:, a], objects) for a in range(3)], 1)
        centres /= np.bincount(object_of, weight, objects)[:, None]
        counts = np.bincount(object_of, minlength=objects)
        blocks = -(-counts // k.COARSE_BLOCK)
        block_offsets = np.concatenate([[0], np.cumsum(blocks)])
        order = np.argsort(object_of, kind="stable")
        rank = np.empty(n, dtype=np.int64)
        rank[order] = np.arange(n) - np.repeat(np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
        row_of = block_offsets[object_of] * k.COARSE_BLOCK + rank  # each object starts a fresh block
        t, dev = m.types, m.device
        self.offsets = wp.array(x - centres[object_of], dtype=t.Vec3, device=dev)
        self.object_of = wp.array(object_of.astype(np.int32), dtype=wp.int32, device=dev)
        self.row_of = wp.array(row_of.astype(np.int32), dtype=wp.int32, device=dev)
        self.block_offsets = wp.array(block_offsets.astype(np.int32), dtype=wp.int32, device=dev)
        self.terms = wp.zeros((int(block_offsets[-1]) * k.COARSE_BLOCK, k.TERMS), dtype=t.Real, device=dev)
        self.coefficients = wp.zeros((objects, 4), dtype=t.Vec3, device=dev)
        self.delta = wp.zeros(n, dtype=t.Vec3, device=dev)
        self.objects = objects
        self._version = m.version

    def apply(self, q: wp.array, q_hat: wp.array, contact_state: wp.array, dt: float) -> None:
        """Move the free vertices of q by δ = Φ (ΦᵀAΦ)⁻¹ Φᵀ r, r the residual
        behind the Jacobi point q_hat, and update q_hat to the moved iterate."""
        m, k = self.model, self.kernels
        inv_dt2 = m.types.Real(1.0 / (dt * dt))
        csr = [m.row_offsets, m.columns, m.values]
        self.launches.launch("coarse terms", k.coarse_terms, m.particle_count,
                             inputs=[q, q_hat, self.offsets, self.row_of, m.pinned, contact_state, m.mass,
                                     inv_dt2, m.diagonal, *csr], outputs=[self.terms])
        lanes = k.COARSE_BLOCK if m.device.is_cuda else 1
        self.launches.launch("coarse solve", k.coarse_solve, (self.objects, lanes), block_dim=lanes,
                             inputs=[self.terms, self.block_offsets], outputs=[self.coefficients])
        self.launches.launch("coarse move", k.coarse_move, m.particle_count,
                             inputs=[self.offsets, self.object_of, self.coefficients, m.pinned, contact_state],
                             outputs=[q, self.delta])
        self.launches.launch("coarse jacobi", k.coarse_jacobi, m.particle_count,
                             inputs=[self.delta, m.pinned, contact_state, m.mass, inv_dt2, m.diagonal, *csr],
                             outputs=[q_hat])
