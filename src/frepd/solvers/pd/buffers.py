"""The device arrays of the PD step loop, named by what they hold."""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from frepd.physics.model import Model
from frepd.solvers.pd.kernels import load


def median_edge_length(model: Model) -> float:
    """Median rest length (m) of the vertex pairs the constraints couple (inf if none)."""
    coupled = model.internal_stiffness_matrix.tocoo()  # either order gives the same lengths
    pairs = coupled.row < coupled.col
    if not pairs.any():
        return math.inf
    x = model.internal_rest_positions
    return float(np.median(np.linalg.norm(x[coupled.row[pairs]] - x[coupled.col[pairs]], axis=1)))


class StepBuffers:
    """Device arrays of the iteration for ``model``, with room for ``history_capacity`` checks
    in the energy and gradient histories. The prediction, the iterates, the best iterate, the
    shifted start and the contact targets are moves from the step's start (m), not positions
    (docs/design.md, "Precision")."""

    def __init__(self, model: Model, history_capacity: int):
        t, dev = model.types, model.device
        n, nc = model.particle_count, max(model.constraint_count, 1)
        block = load("reductions", model.precision).REDUCTION_BLOCK

        def zeros(count, dtype):
            return wp.zeros(count, dtype=dtype, device=dev)

        self.prediction, self.rhs, self.jacobi_increment = zeros(n, t.Vec3), zeros(n, t.Vec3), zeros(n, t.Vec3)
        self.iterates = [zeros(n, t.Vec3), zeros(n, t.Vec3)]  # current and previous, roles swap
        self.best = zeros(n, t.Vec3)
        self.shifted_start = zeros(n, t.Vec3)
        self.component_shift = zeros(n, t.Vec3)  # one per connected component (at most n)
        self.component_lift = zeros(n, wp.int32)
        self.slots, self.constraint_energy = zeros(max(model.slot_count, 1), t.Vec3), zeros(nc, t.Real)
        self.vertex_energy, self.residual_sq = zeros(n, t.Real), zeros(n, t.Real)
        g = load("layout", model.precision)
        self.contacts = g.Contacts()
        self.contacts.state, self.contacts.target = zeros(n, wp.int32), zeros(n, t.Vec3)
        self.contacts.normal, self.contacts.force = zeros(n, t.Vec3), zeros(n, t.Vec3)
        self.contacts.friction = zeros(n, t.Real)
        self.constraint_blocks = (nc + block - 1) // block
        self.vertex_blocks = (n + block - 1) // block
        self.energy_partials = zeros(self.constraint_blocks + self.vertex_blocks, t.Real)
        self.residual_partials = zeros(self.vertex_blocks, t.Real)
        self.history_capacity = history_capacity
        self.energy_history = zeros(history_capacity, t.Real)
        self.gradient_history = zeros(history_capacity, t.Real)
        self.sched = zeros(g.SCHED_SIZE, t.Real)
        self.params = zeros(g.PARAM_SIZE, t.Real)
        self.running = zeros(1, wp.int32)
