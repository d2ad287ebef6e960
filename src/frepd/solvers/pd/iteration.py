"""The launches of a PD step's jobs on the solver's buffers: contact, local step and residual,
the combine, the reductions and convergence check, the first iterate. :class:`PDSolver` strings
them together into a step (solvers/pd/solver.py)."""

from __future__ import annotations

import numpy as np
import warp as wp

from frepd.physics.model import Control, Model, State
from frepd.solvers.pd.buffers import StepBuffers, median_edge_length
from frepd.solvers.pd.launches import RecordedLaunches
from frepd.solvers.pd.local_step import LocalStep
from frepd.solvers.pd.steps import GlobalStep
from frepd.solvers.pd.surface_contact import SurfaceContact

# a held vertex rests on its collider (and lifts its body in the shifted first iterate) when its
# contact target and its normal motion over the step apart from the fall (h v) are both within
# this fraction of one step's fall h²|g| (first_iterate.resting); otherwise it is arriving
RESTING_GAP = 0.1
# a held vertex the prediction pushed deeper than this many median rest edges into its collider
# is lifted with its body in the shifted first iterate (first_iterate.shifted_start)
SQUASH_LAYERS = 0.5
# rounds of clamp and detection that carry a step's first iterate towards its start (_approach)
APPROACH_ROUNDS = 4


class IterationLaunches:
    """The jobs of a step on ``model`` as launches (through ``launches``, recorded) of the solver
    kernels ``kernels`` (solvers.pd.kernels.step_kernels) on the buffers given to :meth:`use`."""

    def __init__(self, model: Model, kernels, launches: RecordedLaunches):
        self.model, self.kernels, self.launches = model, kernels, launches
        self.buffers: StepBuffers | None = None
        self.local_step: LocalStep | None = None
        self._colliders = None  # the contact kernels' Colliders struct, built at first use
        self._squash_depth = SQUASH_LAYERS * median_edge_length(model)
        self.surface_contact = SurfaceContact(model, launches)

    def use(self, buffers: StepBuffers) -> None:
        """Launch on ``buffers`` from now on."""
        self.buffers = buffers
        self.local_step = LocalStep(self.model, self.launches, buffers.slots, buffers.constraint_energy)

    def lanes(self) -> int:
        """Threads per tile: a CUDA block shares the reduction; on the CPU one thread sums the
        tile (more would each walk it)."""
        return self.kernels.reductions.REDUCTION_BLOCK if self.model.device.is_cuda else 1

    # -- contact and combine --------------------------------------------------------------
    def _contact_arguments(self, q_start: wp.array, dt: float) -> list:
        """The contact kernels' arguments after the iterates."""
        m, b = self.model, self.buffers
        if self._colliders is None:  # the model's collider arrays: allocated once, poses set in place
            self._colliders = self.kernels.contact.Colliders()
            for name in ("kinds", "positions", "rotations", "sizes", "velocities", "frictions", "meshes"):
                setattr(self._colliders, name, getattr(m, f"collider_{name}"))
        return [q_start, m.pinned, m.types.Real(dt), self._colliders, m.contact_offset, b.contacts]

    def contact(self, q: wp.array, q_previous: wp.array, q_start: wp.array, dt: float) -> None:
        """Resolve the contact of iterate q (q_previous: the iterate before it)."""
        if self.model.collider_count:
            self.launches.launch("contact", self.kernels.contact.resolve_contacts, self.model.particle_count,
                                 inputs=[q, q_previous, *self._contact_arguments(q_start, dt)], outputs=[])

    def combine(self, q: wp.array, q_previous: wp.array, q_start: wp.array, dt: float, step: GlobalStep) -> None:
        """The Chebyshev combine into q_previous, with the contact of that new iterate in the same
        pass when the model has colliders, then clamped to the surface contact's bounds."""
        m, b = self.model, self.buffers
        combine = [q_previous, q, b.jacobi_increment, b.best, b.sched, int(step.relaxed)]
        if m.collider_count:
            self.launches.launch("combine and contact", self.kernels.contact.combine_and_resolve, m.particle_count,
                                 inputs=[*combine, *self._contact_arguments(q_start, dt)], outputs=[])
        else:
            self.launches.launch("combine", self.kernels.combine.combine, m.particle_count, inputs=combine,
                                 outputs=[])
        self.surface_contact.clamp(q_previous)

    # -- evaluation and checks ------------------------------------------------------------
    def evaluate(self, q: wp.array, q_start: wp.array, control: Control, dt: float) -> None:
        """Local step and residual at iterate q: residual (the reduced steps' right-hand side),
        Jacobi increment, energy terms."""
        m, b, sc = self.model, self.buffers, self.surface_contact
        self.local_step.run(q_start, q, control)
        sc.evaluate(q, dt)
        self.launches.launch("residual", self.kernels.residual.residual, m.particle_count,
                             inputs=[q, b.prediction, q_start, m.mass, m.types.Real(1.0 / (dt * dt)),
                                     m.types.Real(dt), m.pinned, control.pin_targets, b.contacts,
                                     m.collider_velocities, m.inc_offsets, m.inc_slot, b.slots, m.diagonal, sc.force,
                                     sc.weight, sc.energy],
                             outputs=[b.rhs, b.jacobi_increment, b.vertex_energy, b.residual_sq])

    def _reduce(self) -> None:
        """Block partials of the latest evaluation's objective and squared gradient norm."""
        r, b, lanes = self.kernels.reductions, self.buffers, self.lanes()
        self.launches.launch("constraint sums", r.block_sums, (b.constraint_blocks, lanes), block_dim=lanes,
                             inputs=[b.constraint_energy, 0], outputs=[b.energy_partials])
        self.launches.launch("vertex sums", r.block_sums_pair, (b.vertex_blocks, lanes), block_dim=lanes,
                             inputs=[b.vertex_energy, b.residual_sq, b.constraint_blocks],
                             outputs=[b.energy_partials, b.residual_partials])

    def _objective_into(self, slot: int) -> None:
        """sched[slot] = objective of the latest evaluation."""
        b, lanes = self.buffers, self.lanes()
        self._reduce()
        self.launches.launch("objective", self.kernels.reductions.energy_total, (1, lanes), block_dim=lanes,
                             inputs=[b.energy_partials, slot], outputs=[b.sched])

    def check(self, q: wp.array) -> None:
        """Convergence check of iterate q (block reductions, guard, best iterate, stop test)."""
        c, b, n, lanes = self.kernels.convergence, self.buffers, self.model.particle_count, self.lanes()
        self._reduce()
        self.launches.launch("check", c.check, (1, lanes), block_dim=lanes,
                             inputs=[b.energy_partials, b.residual_partials, b.params],
                             outputs=[b.sched, b.energy_history, b.gradient_history, b.running])
        self.launches.launch("keep best", c.keep_best, n, inputs=[q, b.sched], outputs=[b.best])

    # -- the first iterate ----------------------------------------------------------------
    def first_iterate(self, state_in: State, control: Control, dt: float) -> None:
        """Of the prediction (in iterates[0], contact resolved) and the shifted start (each
        component moved by the correction of its resting held vertices, or lifted rigidly out of
        the collider at an impact: first_iterate.shifted_start), keep the one with the lower
        objective as the first iterate, evaluated (only the prediction without colliders or gravity)."""
        m, f, b = self.model, self.kernels.first_iterate, self.buffers
        cur, prev = b.iterates
        if m.collider_count and any(m.gravity):
            self.evaluate(cur, state_in.q, control, dt)
            self._objective_into(self.kernels.layout.SCHED_PREDICTION_ENERGY)
            gap = m.types.Real(RESTING_GAP * dt * dt * float(np.linalg.norm(m.gravity)))
            self.launches.launch("held shift", f.held_shift, m.component_count,
                                 inputs=[m.component_offsets, m.component_vertices, b.prediction, b.contacts, cur,
                                         m.types.Vec3(*(np.asarray(m.gravity) * dt * dt)), gap],
                                 outputs=[b.component_shift, b.component_lift])
            self.launches.launch("shifted start", f.shifted_start, m.particle_count,
                                 inputs=[b.prediction, m.pinned, b.contacts, m.vertex_component, b.component_shift,
                                         b.component_lift, m.types.Real(self._squash_depth), cur],
                                 outputs=[b.shifted_start])
            self.evaluate(b.shifted_start, state_in.q, control, dt)
            self._objective_into(self.kernels.layout.SCHED_SHIFTED_ENERGY)
            self.launches.launch("pick start", f.pick_start, m.particle_count,
                                 inputs=[b.shifted_start, b.sched, b.contacts], outputs=[cur, prev])
        if self.surface_contact.active:
            self._approach(cur, prev)
        self.evaluate(cur, state_in.q, control, dt)

    def _approach(self, cur: wp.array, prev: wp.array) -> None:
        """Make the first iterate in ``cur`` safe: clamp it to the contact bounds, and where they
        held, detect again there and clamp the same start anew, APPROACH_ROUNDS times (so a step's
        start keeps up to that many bounds' worth of its motion); ``prev`` = ``cur`` after."""
        copy, n, b = self.kernels.combine.copy_vec3, self.model.particle_count, self.buffers
        self.launches.launch("keep start", copy, n, inputs=[cur, b.shifted_start], outputs=[])
        for k in range(APPROACH_ROUNDS):
            if k:
                self.launches.launch("restart", copy, n, inputs=[b.shifted_start, cur], outputs=[])
            self.surface_contact.clamp(cur)
        self.launches.launch("clamped start", copy, n, inputs=[cur, prev], outputs=[])
