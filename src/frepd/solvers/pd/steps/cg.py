"""Global step by Warp's Jacobi-preconditioned conjugate gradients on the pinned-eliminated
system (pinned rows replaced by identity), warm-started at the current iterate."""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp
import warp as wp
import warp.sparse as wps
from warp.optim.linear import cg, preconditioner

from frepd.physics.model import Model
from frepd.solvers.pd.steps.base import GlobalStep


class ConjugateGradient(GlobalStep):
    name = "cg"
    reduced = True
    capturable = False  # warp.optim.linear.cg checks its residual on the host

    def __init__(self, cg_iterations: int = 10):
        super().__init__(cg_iterations)
        self._key = None
        self._matrix = None
        self._preconditioner = None
        self._setup_ms = 0.0

    def prepare(self, model: Model, dt: float) -> None:
        key = (model.version, dt)
        if key == self._key:
            return
        t0 = time.perf_counter()
        pinned = model.pinned_mask
        keep = sp.diags((~pinned).astype(float))
        reduced = (keep @ model.system_matrix(dt) @ keep + sp.diags(pinned.astype(float))).tocoo()
        blocks = reduced.data[:, None, None] * np.eye(3)[None]
        dev = model.device
        self._matrix = wps.bsr_from_triplets(
            model.particle_count, model.particle_count,
            wp.array(reduced.row.astype(np.int32), dtype=wp.int32, device=dev),
            wp.array(reduced.col.astype(np.int32), dtype=wp.int32, device=dev),
            wp.array(blocks, dtype=model.types.Mat33, device=dev))
        self._preconditioner = preconditioner(self._matrix, "diag")
        self._key = key
        self._setup_ms = 1e3 * (time.perf_counter() - t0)

    def solve(self, q: wp.array, rhs: wp.array, q_hat: wp.array) -> None:
        wp.copy(q_hat, q)
        cg(self._matrix, rhs, q_hat, tol=1e-12, maxiter=self.cg_iterations, M=self._preconditioner,
           check_every=0, use_cuda_graph=False)

    @property
    def setup_ms(self) -> float:
        return self._setup_ms
