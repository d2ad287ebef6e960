"""The affine coarse-space correction of the Jacobi-type global steps (solvers/pd/kernels/coarse.py): per
connected object, the iterate moves by the Galerkin solution of the global step over the object's
12 affine modes, which Jacobi-type iterations converge only over many element rings."""

from __future__ import annotations

import numpy as np
import warp as wp

from frepd.physics.model import Model
from frepd.solvers.pd.kernels import load
from frepd.solvers.pd.launches import RecordedLaunches


class CoarseCorrection:
    """The coarse space of ``model`` (objects = connected components of K, weights from the rest
    shape, K W), rebuilt when ``model.version`` changes, and :meth:`apply`, two launches."""

    def __init__(self, model: Model, launches: RecordedLaunches):
        self.model = model
        self.launches = launches
        self.kernels = load("coarse", model.precision)
        self._version: int | None = None

    def prepare(self) -> None:
        """(Re)build the coarse space and its buffers if the model changed (outside any capture)."""
        m = self.model
        if self._version == m.version:
            return
        object_of = m.vertex_component.numpy()
        objects = m.component_count
        x = m.internal_rest_positions.astype(np.float64)
        weight = np.maximum(m.internal_masses, 0.0) + 1e-30  # pinned vertices may carry no mass
        centres = np.stack([np.bincount(object_of, weight * x[:, a], objects) for a in range(3)], 1)
        centres /= np.bincount(object_of, weight, objects)[:, None]
        offsets = x - centres[object_of]
        t, dev = m.types, m.device
        self.offsets = wp.array(offsets, dtype=t.Vec3, device=dev)
        # K [1, w] in float64: K W vanishes in an object's interior (the patch test), so summing it
        # from the rounded CSR on the device would leave only rounding noise there
        stiffness_weights = m.internal_stiffness_matrix @ np.hstack([np.ones((len(x), 1)), offsets])
        self.stiffness_weights = wp.array(stiffness_weights, dtype=t.Vec4, device=dev)
        self.coefficients = wp.zeros((objects, 4), dtype=t.Vec3, device=dev)
        self.corrected = wp.zeros(objects, dtype=wp.int32, device=dev)
        self.near_held = wp.zeros(m.particle_count, dtype=wp.int32, device=dev)  # all clear between applies
        self._version = m.version

    def apply(self, q: wp.array, increment: wp.array, contact_state: wp.array, dt: float) -> None:
        """Move the free vertices of q by δ = Φ (ΦᵀAΦ)⁻¹ Φᵀ r, r the residual behind the Jacobi
        increment (D⁻¹ r), and update the increment to the moved iterate's."""
        m, k = self.model, self.kernels
        inv_dt2 = m.types.Real(1.0 / (dt * dt))
        common = [m.pinned, contact_state, m.mass, inv_dt2, m.diagonal, m.row_offsets, m.columns, m.values]
        lanes = k.COARSE_LANES if m.device.is_cuda else 1
        self.launches.launch("coarse solve", k.coarse_solve, (m.component_count, lanes), block_dim=lanes,
                             inputs=[q, increment, self.offsets, self.stiffness_weights, m.component_offsets,
                                     m.component_vertices, *common],
                             outputs=[self.coefficients, self.corrected, self.near_held])
        threads = m.particle_count if m.device.is_cuda else 1
        self.launches.launch("coarse move", k.coarse_move, threads,
                             inputs=[self.offsets, self.stiffness_weights, m.vertex_component, self.coefficients,
                                     self.corrected, *common, self.near_held, threads],
                             outputs=[q, increment])
