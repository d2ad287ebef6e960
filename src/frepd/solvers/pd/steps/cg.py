"""Global step by Warp's Jacobi-preconditioned conjugate gradients on the system with the held
vertices (pinned, or held by contact) eliminated (their rows replaced by identity), in correction
form from the current iterate (A δ = r from δ = 0, the move the combine applies); one matrix per held set, model
version and dt."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import warp as wp
import warp.sparse as wps
from warp.optim.linear import cg, preconditioner

from frepd.physics.model import Model
from frepd.solvers.pd.steps.base import GlobalStep
from frepd.solvers.pd.steps.held import HeldSetCache


def _reduced_matrix(model: Model, dt: float, held: np.ndarray):
    keep = sp.diags((~held).astype(float))
    reduced = (keep @ model.internal_system_matrix(dt) @ keep + sp.diags(held.astype(float))).tocoo()
    blocks = reduced.data[:, None, None] * np.eye(3)[None]
    dev = model.device
    matrix = wps.bsr_from_triplets(
        model.particle_count, model.particle_count,
        wp.array(reduced.row.astype(np.int32), dtype=wp.int32, device=dev),
        wp.array(reduced.col.astype(np.int32), dtype=wp.int32, device=dev),
        wp.array(blocks, dtype=model.types.Mat33, device=dev))
    return matrix, preconditioner(matrix, "diag")


class ConjugateGradient(GlobalStep):
    """Warp's Jacobi-preconditioned CG, ``cg_iterations`` iterations per global step, on the system with the
    held vertices eliminated."""

    name = "cg"
    reduced = True
    capturable = False  # warp.optim.linear.cg checks its residual on the host

    def __init__(self, cg_iterations: int = 10):
        super().__init__(cg_iterations)
        self._matrices = HeldSetCache(_reduced_matrix)
        self._model = None
        self._dt = None

    def prepare(self, model: Model, dt: float) -> None:
        """Build (or take from the cache) the reduced matrix and its diagonal preconditioner for steps of ``dt``
        s on ``model``, with the pinned vertices held."""
        self._model, self._dt = model, dt
        self._matrices.get(model, dt, None)

    def solve(self, rhs: wp.array, increment: wp.array, contact_state: wp.array) -> None:
        """Overwrite ``increment`` with CG's δ from δ = 0 for A_ff δ_f = rhs_f; the rows of the held vertices
        (pinned, or ``contact_state`` != 0) are identity, so δ = rhs there (:meth:`GlobalStep.solve`)."""
        matrix, M = self._matrices.get(self._model, self._dt, contact_state)
        increment.zero_()
        cg(matrix, rhs, increment, tol=1e-12, maxiter=self.cg_iterations, M=M, check_every=0, use_cuda_graph=False)
