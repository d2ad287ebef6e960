"""Exact global step: A_ff q_f = b_f - A_fp q_p solved with a sparse LU factorisation of the
free-vertex block (SciPy, on the host), refactorised when the model or dt change."""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse.linalg as spla
import warp as wp

from frepd.physics.model import Model
from frepd.solvers.pd.steps.base import GlobalStep


class Direct(GlobalStep):
    name = "direct"
    reduced = True
    capturable = False

    def __init__(self, cg_iterations: int = 10):
        super().__init__(cg_iterations)
        self._key = None
        self._free = None
        self._lu = None
        self._setup_ms = 0.0

    def prepare(self, model: Model, dt: float) -> None:
        key = (model.version, dt)
        if key == self._key:
            return
        t0 = time.perf_counter()
        free = model.free_indices
        A = model.system_matrix(dt)
        self._lu = spla.splu(A[free][:, free].tocsc(), permc_spec="MMD_AT_PLUS_A")
        self._free = free
        self._key = key
        self._setup_ms = 1e3 * (time.perf_counter() - t0)

    def solve(self, q: wp.array, rhs: wp.array, q_hat: wp.array) -> None:
        x = q_hat.numpy()
        x[self._free] = self._lu.solve(rhs.numpy()[self._free].astype(np.float64))
        q_hat.assign(x)

    @property
    def setup_ms(self) -> float:
        return self._setup_ms
