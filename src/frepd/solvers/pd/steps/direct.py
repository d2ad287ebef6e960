"""Exact global step: A_ff q_f = b_f - A_fh q_h (f free, h held: pinned or held by contact)
solved with a sparse LU factorisation (SciPy, on the host), one per held set, model version and dt,
in correction form: A_ff δ_f = r_f (the residual at the iterate), q_f + δ_f."""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse.linalg as spla
import warp as wp

from frepd.physics.model import Model
from frepd.solvers.pd.steps.base import GlobalStep
from frepd.solvers.pd.steps.held import HeldSetCache


def _factorise(model: Model, dt: float, held: np.ndarray):
    free = np.flatnonzero(~held)
    A = model.internal_system_matrix(dt)
    return free, spla.splu(A[free][:, free].tocsc(), permc_spec="MMD_AT_PLUS_A")


class Direct(GlobalStep):
    """Exact global step by a sparse LU of A_ff on the host, one per held set, model version and dt."""

    name = "direct"
    reduced = True
    capturable = False

    def __init__(self, cg_iterations: int = 10):
        super().__init__(cg_iterations)
        self._factors = HeldSetCache(_factorise)
        self._model = None
        self._dt = None
        self._setup_ms = 0.0

    def prepare(self, model: Model, dt: float) -> None:
        """Factorise A_ff for steps of ``dt`` s on ``model`` with the pinned vertices held (cached), timed into
        :attr:`setup_ms`."""
        t0 = time.perf_counter()
        self._model, self._dt = model, dt
        self._factors.get(model, dt, None)
        self._setup_ms = 1e3 * (time.perf_counter() - t0)

    def solve(self, rhs: wp.array, increment: wp.array, contact_state: wp.array) -> None:
        """Overwrite ``increment`` with the exact move: δ_f = A_ff⁻¹ rhs_f on the free rows, δ = rhs (the
        displacement to the targets) on the held rows (pinned, or ``contact_state`` != 0)."""
        free, lu = self._factors.get(self._model, self._dt, contact_state)
        delta = rhs.numpy().astype(np.float64)  # held rows: the displacement to their targets
        delta[free] = lu.solve(delta[free])
        increment.assign(delta)

    @property
    def setup_ms(self) -> float:
        """Time of the last :meth:`prepare` (factorisation or cache hit), ms."""
        return self._setup_ms
