"""Anderson acceleration of the local/global loop (Peng et al. 2018, "Anderson acceleration for
geometry optimization and physics simulation", TOG 37(4)): the launches of one accelerated
iteration (solvers/pd/kernels/anderson.py) and their buffers. All work is device launches in a fixed order
(the safeguard's fallback a ``wp.capture_if`` branch), so a captured CUDA graph still holds the
whole step."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import warp as wp

from frepd.physics.model import Model
from frepd.solvers.pd.kernels import load
from frepd.solvers.pd.launches import RecordedLaunches

# added to the unit diagonal of the scaled Gram matrix: it bounds θ where the differences are
# nearly dependent (rounding noise of float32 products sits near 1e-7 of the diagonal)
REGULARIZATION = {"float32": 1e-6, "float64": 1e-12}


class Anderson:
    """AA(``window``) of the plain iteration of a PD step on ``model`` (``relaxed``: the global
    step's move is scaled by γ, as the combine does).

    Per step: :meth:`start` after the first iterate is evaluated; per iteration :meth:`mix`
    once the plain map has put G(x_k) into its iterate buffer, then :meth:`safeguard` once the
    iterate is evaluated."""

    def __init__(self, model: Model, launches: RecordedLaunches, window: int, relaxed: bool):
        t, dev = model.types, model.device
        self.model, self.launches, self.window, self.relaxed = model, launches, window, bool(relaxed)
        self.kernels = load("anderson", model.precision)
        self.reductions = load("reductions", model.precision)
        self.layout = load("layout", model.precision)
        self.combine_kernels = load("combine", model.precision)
        block = self.reductions.REDUCTION_BLOCK
        n = model.particle_count
        self.blocks_per_column = (n + block - 1) // block
        self.stride = self.blocks_per_column * block  # padded length of one product column
        self.column_stride = (self.blocks_per_column + block - 1) // block * block
        self.regularization = t.Real(REGULARIZATION[model.precision])
        self.state = wp.zeros(self.kernels.STATE_SIZE, dtype=t.Real, device=dev)
        self.redo = wp.zeros(1, dtype=wp.int32, device=dev)
        self.f_previous = wp.zeros(n, dtype=t.Vec3, device=dev)
        self.move_previous = wp.zeros(n, dtype=t.Vec3, device=dev)
        self.x_previous = wp.zeros(n, dtype=t.Vec3, device=dev)
        self.g_plain = wp.zeros(n, dtype=t.Vec3, device=dev)
        self.df = wp.zeros((window, n), dtype=t.Vec3, device=dev)
        self.dg = wp.zeros((window, n), dtype=t.Vec3, device=dev)
        self.products = wp.zeros(2 * window * self.stride, dtype=t.Real, device=dev)
        self.partials = wp.zeros(2 * window * self.column_stride, dtype=t.Real, device=dev)
        self.sums = wp.zeros(2 * window, dtype=t.Real, device=dev)
        self.gram = wp.zeros(window * window, dtype=t.Real, device=dev)
        self.factor = wp.zeros(window * window, dtype=t.Real, device=dev)
        self.theta = wp.zeros(window, dtype=t.Real, device=dev)
        # the objective's terms at the accepted iterate, and their changes (padded blocks)
        constraints = max(model.constraint_count, 1)
        self.constraint_stride = (constraints + block - 1) // block * block
        self.change_blocks = (self.constraint_stride + n + block - 1) // block
        self.accepted_constraint = wp.zeros(constraints, dtype=t.Real, device=dev)
        self.accepted_vertex = wp.zeros(n, dtype=t.Real, device=dev)
        self.change = wp.zeros(self.change_blocks * block, dtype=t.Real, device=dev)
        self.change_partials = wp.zeros((self.change_blocks + block - 1) // block * block, dtype=t.Real,
                                        device=dev)

    def _lanes(self) -> int:
        # threads per tile: a CUDA block shares the reduction; on the CPU one thread sums the tile
        return self.reductions.REDUCTION_BLOCK if self.model.device.is_cuda else 1

    def _keep_energies(self, constraint_energy: wp.array, vertex_energy: wp.array, always: bool) -> None:
        threads = self.constraint_stride + self.model.particle_count
        self.launches.launch("anderson keep", self.kernels.keep_energies, threads,
                             inputs=[constraint_energy, vertex_energy, self.redo, int(always), self.constraint_stride],
                             outputs=[self.accepted_constraint, self.accepted_vertex])

    def start(self, constraint_energy: wp.array, vertex_energy: wp.array) -> None:
        """Empty history; the first iterate (its objective's terms: ``constraint_energy``,
        ``vertex_energy``, J) is the accepted one."""
        wp.launch(self.kernels.start, 1, device=self.model.device, outputs=[self.state])
        self._keep_energies(constraint_energy, vertex_energy, True)

    def mix(self, x: wp.array, g_x: wp.array, increment: wp.array, contact_state: wp.array,
            sched: wp.array) -> None:
        """Overwrite g_x = G(x) (x: the previous iterate, ``increment`` the global step's move from
        it, before the relaxation γ) with the accelerated iterate G(x) - ΔG θ; G(x) is kept for the
        safeguard. ``sched``: the step's schedule (γ; an iteration the divergence guard sent back to
        the best iterate restarts the history)."""
        a, m, lanes = self.kernels, self.model, self._lanes()
        hold = int(self.layout.SCHED_HOLD)
        self.launches.launch("anderson differences", a.differences, self.stride,
                             inputs=[x, g_x, increment, m.pinned, contact_state, sched, hold, int(self.relaxed),
                                     self.state, self.window, self.stride],
                             outputs=[self.f_previous, self.move_previous, self.x_previous, self.g_plain, self.df,
                                      self.dg, self.products])
        self.launches.launch("anderson sums", self.reductions.column_sums,
                             (2 * self.window * self.blocks_per_column, lanes), block_dim=lanes,
                             inputs=[self.products, self.blocks_per_column, self.column_stride],
                             outputs=[self.partials])
        self.launches.launch("anderson solve", a.solve, (1, lanes), block_dim=lanes,
                             inputs=[self.partials, self.column_stride, self.window, sched, hold,
                                     self.regularization, self.state],
                             outputs=[self.sums, self.gram, self.factor, self.theta])
        self.launches.launch("anderson mix", a.mix, m.particle_count,
                             inputs=[x, self.f_previous, m.pinned, contact_state, self.state, self.dg,
                                     self.theta],
                             outputs=[g_x])

    def safeguard(self, q: wp.array, evaluate: Callable[[wp.array], None], constraint_energy: wp.array,
                  vertex_energy: wp.array) -> None:
        """Peng's energy-decrease safeguard for the iterate q just evaluated (its objective's terms
        in ``constraint_energy`` / ``vertex_energy``, J): if its objective is not below the last
        accepted one, q becomes the plain iterate G(x_k) again, is re-evaluated (``evaluate(q)``
        refills both arrays) and the history restarts."""
        a, lanes = self.kernels, self._lanes()
        self.launches.launch("anderson change", a.energy_change, self.change.shape[0],
                             inputs=[constraint_energy, vertex_energy, self.accepted_constraint,
                                     self.accepted_vertex, self.constraint_stride], outputs=[self.change])
        self.launches.launch("anderson change sums", self.reductions.column_sums, (self.change_blocks, lanes),
                             block_dim=lanes,
                             inputs=[self.change, self.change_blocks, self.change_partials.shape[0]],
                             outputs=[self.change_partials])
        self.launches.launch("anderson accept", a.accept, (1, lanes), block_dim=lanes,
                             inputs=[self.change_partials], outputs=[self.state, self.redo])
        self._keep_energies(constraint_energy, vertex_energy, False)

        def plain() -> None:
            self.launches.launch("anderson plain", self.combine_kernels.copy_vec3, self.model.particle_count,
                                 inputs=[self.g_plain], outputs=[q])
            evaluate(q)
            self._keep_energies(constraint_energy, vertex_energy, True)

        wp.capture_if(self.redo, on_true=plain)

    def counts(self) -> dict[str, int]:
        """Accelerated iterates accepted and replaced by the safeguard in the last step (a read;
        for tests and benchmarks, not for the loop)."""
        a, state = self.kernels, self.state.numpy().astype(np.float64)
        return {"accepted": int(state[a.STATE_ACCEPTANCES]), "rejected": int(state[a.STATE_REJECTIONS])}
