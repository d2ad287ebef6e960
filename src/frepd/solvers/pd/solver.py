"""The PD step loop (Bouaziz et al. 2014): prediction, contact, then local/global iterations with
convergence checks every ``check_every`` iterations, a fixed count or a tolerance stop, the best
iterate kept, and the step's statistics read back in one small transfer."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
import warp as wp

from frepd.errors import FrepdInputError
from frepd.physics.model import Control, Model, State
from frepd.solvers import parameters as params
from frepd.solvers.pd import options, tuning_cache
from frepd.solvers.pd.anderson import Anderson
from frepd.solvers.pd.coarse import CoarseCorrection
from frepd.solvers.pd.kernels import load, step_kernels
from frepd.solvers.pd.launches import GraphCache, RecordedLaunches
from frepd.solvers.pd.local_step import LocalStep
from frepd.solvers.pd.options import SolverOptions
from frepd.solvers.pd.stats import StepStats
from frepd.solvers.pd.steps import GLOBAL_STEPS, GlobalStep
from frepd.solvers.pd.tuning import Tuning, probe_cost, tune, tuning_inputs

CONVERGED_RATIO = 1e-2  # relative gradient norm that counts as converged when no tolerance is set
MAX_RESTARTS = 32
# "ended above its best" (and a rise the guard counts) must exceed this fraction of the objective
SLACK = 1e-2
# the guard's late-divergence test (kernels/global_step.rose_late) compares a rise with the checks
# of this many iterations before the sequence minimum; the rise must exceed LATE_RISE_FLOOR of
# the objective, or SLACK where colliders make the objective wander. Largest such rises of
# healthy float32 runs (auto ρ, guard off): 6e-7 (spot, boxes, standard-test step, 1536 iterations),
# 8e-5 (paper test 1 at 1024 iterations: ε creeps up once converged), 2e-4 with colliders
# (sheet-drape); late divergences on spot (E = 1e5) are caught at the same check with 1e-5 or 1e-3
GUARD_BACK = 64
LATE_RISE_FLOOR = 1e-3
# a held vertex rests on its collider (and lifts its body in the shifted first iterate) when its
# contact target and its normal motion over the step apart from the fall (h v) are both within
# this fraction of one step's fall h²|g| (kernels/global_step.resting); otherwise it is arriving
RESTING_GAP = 0.1
# a held vertex the prediction pushed deeper than this many median rest edges into its collider
# is lifted with its body in the shifted first iterate (see kernels/global_step.shifted_start)
SQUASH_LAYERS = 0.5


@dataclass(frozen=True)
class _Run:
    """What one call of the iteration loop does."""

    step: GlobalStep
    rho: float
    gamma: float
    iterations: int  # fixed count, or the limit when a tolerance is set
    check_every: int
    tolerance: float | None
    guard: bool
    history: bool
    graph: bool
    coarse: bool  # affine coarse correction before each iteration's global step


def _median_edge_length(model: Model) -> float:
    """Median rest length (m) of the vertex pairs the constraints couple (inf if none)."""
    coupled = model.internal_stiffness_matrix.tocoo()  # either order gives the same lengths
    pairs = coupled.row < coupled.col
    if not pairs.any():
        return math.inf
    x = model.internal_rest_positions
    return float(np.median(np.linalg.norm(x[coupled.row[pairs]] - x[coupled.col[pairs]], axis=1)))


class _Buffers:
    """Device arrays of the iteration, named by what they hold."""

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
        g = step_kernels(model.precision)
        self.contacts = g.layout.Contacts()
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
        self.sched = zeros(g.layout.SCHED_SIZE, t.Real)
        self.params = zeros(g.layout.PARAM_SIZE, t.Real)
        self.running = zeros(1, wp.int32)


class PDSolver:
    """One implicit-Euler step per :meth:`step`, local/global iterations each.

    ``method``: the global step (``METHODS``). ``iterations``: iterations per step, or with a
    ``tolerance`` (gradient norm relative to the larger of ‖∇ε₀‖ and the weight ‖(m_i g)‖,
    checked every ``check_every`` iterations) the step stops there, after at most
    ``max_iterations`` (default ``iterations``, rounded up to a multiple of ``check_every``).
    ``rho``/``gamma``: "auto" or numbers. "auto": γ and a first ρ from Lanczos bounds of D⁻¹A
    on the model's device; ρ refined by probe runs of ``tune_iterations`` where their work fits
    the budget of solvers/pd/tuning.py, else a purely spectral rule (large models); cached in
    memory per model version, dt and every setting the tuning depends on, and on disk per model
    and settings hash (``$FREPD_CACHE_DIR``, else the XDG user cache ``~/.cache/frepd``;
    ``FREPD_CACHE_DIR=""`` turns it off), so a second solver or process starts at once.
    ``guard`` restarts the Chebyshev sequence from
    the best iterate with a smaller ρ (then γ) when the objective becomes non-finite, rises at
    the checks covering ``guard_window`` iterations and has lost a good part of the progress, or
    (late in a sequence) rises above every check of the GUARD_BACK iterations before its minimum.
    ``check_every``: iterations between convergence checks (1 evaluates every iterate, as
    ``bench convergence`` needs). ``history``: StepStats carry the objective and gradient norm of
    every check (one more read per step).
    ``use_graph``: the Jacobi-type loops run as one captured graph (``capture_while`` with a
    tolerance), cached for the last few (state, control, dt, model version) combinations: a CUDA
    graph, or on the CPU Warp's recorded operation stream replayed in C++ without Python between
    launches (paper test 1, 651 particles: 8.0 → 5.2 ms of CPU time per step, bitwise the same
    result). A combination is captured the second time it comes (the first step runs eagerly), so
    fresh states for every step cost no capture that is never replayed. StepStats' local/global
    split is timed only with ``use_graph`` off.
    ``coarse``: the Jacobi-type steps move each object by the Galerkin solution of the global step
    over its 12 affine modes before every global step (solvers/pd/coarse.py), which Jacobi
    iterations alone converge only over many element rings (a stiff object on the ground sags).
    Solids only for now: models with shells run without it (a sheet draped on a sphere diverged).
    ``anderson``: window m of Anderson acceleration AA(m) of the local/global map (0: off;
    Peng et al. 2018, solvers/pd/anderson.py), on the device with Peng's energy-decrease safeguard
    (an accelerated iterate whose objective is not below the last accepted one is replaced by the
    plain one), for every global step. AA mixes the plain iterates of the global step: on the
    Chebyshev steps it takes the place of the Chebyshev weights (ρ unused; γ kept). Measured on
    the stretched-and-twisted spot of ``bench peers`` (docs/benchmarks.md): AA(5) of `direct` 5×
    fewer iterations to a 1e-3 position error; of `chebyshev` in float64 about 4× (stacked on the
    Chebyshev momentum, 1.2–1.6×); in float32 about 3× to 1e-2, but it stalls near 2e-3: the slow
    modes it must see in the differences of the map's values are below the float32 rounding of
    the local step, so use float64 (or ``direct``) with AA for tighter tolerances."""

    def __init__(self, model: Model, options: SolverOptions | str | None = None, iterations: int | None = None,
                 **settings):
        if isinstance(options, SolverOptions):
            given = {"iterations": iterations, **settings} if iterations is not None else settings
            options = dataclasses.replace(options, **given) if given else options
        else:
            options = SolverOptions.build(options, iterations, **settings)
        self.model = model
        self._options = options
        self.global_step = options.step_type(options.cg_iterations)
        self.kernels = step_kernels(model.precision)
        self._colliders = None  # the contact kernels' Colliders struct, built at first use
        self.launches = RecordedLaunches(model.device)
        self.coarse_correction = CoarseCorrection(model, self.launches)
        self.graphs = GraphCache()
        self._tunings: dict = {}
        self._spectra: dict = {}
        self._probe_steps: dict[str, GlobalStep] = {}
        self._control: Control | None = None
        self._shells = model.group("membrane") is not None
        self._squash_depth = SQUASH_LAYERS * _median_edge_length(model)
        self._weight = float(np.linalg.norm(model.masses) * np.linalg.norm(model.gravity))  # ‖(m_i g)‖, N
        self._allocate(self._checks_needed(options.iterations, 1))
        self.anderson = (Anderson(model, self.launches, options.anderson, self.global_step.relaxed)
                         if options.anderson else None)

    # -- settings -------------------------------------------------------------------------
    @property
    def options(self) -> SolverOptions:
        """The solver's settings (make a solver with other ones to change the method, the CG
        iterations or Anderson's window)."""
        return self._options

    def _change(self, **changes) -> None:
        self._options = dataclasses.replace(self._options, **changes)

    @property
    def method(self) -> str:
        """The global step's name."""
        return self._options.method

    @property
    def iterations(self) -> int:
        """Iterations per step (the limit with a tolerance, unless max_iterations was given)."""
        return self._options.iterations

    @iterations.setter
    def iterations(self, value: int) -> None:
        self._change(iterations=value)

    @property
    def guard(self) -> bool:
        """Whether the divergence guard is on."""
        return self._options.guard

    @guard.setter
    def guard(self, value: bool) -> None:
        self._change(guard=value)

    @property
    def use_graph(self) -> bool:
        """Whether the loop runs as one captured graph."""
        return self._options.use_graph

    @use_graph.setter
    def use_graph(self, value: bool) -> None:
        self._change(use_graph=value)

    def set_parameters(self, rho="auto", gamma="auto") -> None:
        """Use these ρ / γ (numbers or "auto") from the next step on; forgets tuned values."""
        self._change(rho=rho, gamma=gamma)
        self._tunings.clear()

    def set_iterations(self, iterations: int) -> None:
        """Iterations per step (and the limit with a tolerance, unless max_iterations was given)."""
        self._change(iterations=iterations)

    # -- buffers --------------------------------------------------------------------------
    def _checks_needed(self, iterations: int, check_every: int) -> int:
        return -(-iterations // check_every) + 1

    def _allocate(self, history_capacity: int) -> None:
        self.buffers = _Buffers(self.model, history_capacity)
        self.local_step = LocalStep(self.model, self.launches, self.buffers.slots, self.buffers.constraint_energy)
        self.graphs.clear()  # captured against the old buffers

    # -- kernels of one iteration ---------------------------------------------------------
    def _contact_arguments(self, q_start: wp.array, dt: float) -> list:
        """The contact kernels' arguments after the iterates."""
        m, b = self.model, self.buffers
        if self._colliders is None:  # the model's collider arrays: allocated once, poses set in place
            self._colliders = self.kernels.contact.Colliders()
            for name in ("kinds", "positions", "rotations", "sizes", "velocities", "frictions", "meshes"):
                setattr(self._colliders, name, getattr(m, f"collider_{name}"))
        return [q_start, m.pinned, m.types.Real(dt), self._colliders, m.contact_offset, b.contacts]

    def _contact(self, q: wp.array, q_previous: wp.array, q_start: wp.array, dt: float) -> None:
        if self.model.collider_count:
            self.launches.launch("contact", self.kernels.contact.resolve_contacts, self.model.particle_count,
                                 inputs=[q, q_previous, *self._contact_arguments(q_start, dt)], outputs=[])

    def _combine(self, q: wp.array, q_previous: wp.array, q_start: wp.array, dt: float, step: GlobalStep) -> None:
        """The Chebyshev combine into q_previous, with the contact of that new iterate in the same
        pass when the model has colliders."""
        m, b = self.model, self.buffers
        combine = [q_previous, q, b.jacobi_increment, b.best, b.sched, int(step.relaxed)]
        if m.collider_count:
            self.launches.launch("combine and contact", self.kernels.contact.combine_and_resolve, m.particle_count,
                                 inputs=[*combine, *self._contact_arguments(q_start, dt)], outputs=[])
        else:
            self.launches.launch("combine", self.kernels.combine.combine, m.particle_count, inputs=combine, outputs=[])

    def _evaluate(self, q: wp.array, q_start: wp.array, control: Control, dt: float) -> None:
        """Local step and residual at iterate q: residual (the reduced steps' right-hand side), Jacobi
        increment, energy terms."""
        m, b = self.model, self.buffers
        self.local_step.run(q, control)
        self.launches.launch("residual", self.kernels.residual.residual, m.particle_count,
                             inputs=[q, b.prediction, q_start, m.mass, m.types.Real(1.0 / (dt * dt)),
                                     m.types.Real(dt), m.pinned, control.pin_targets, b.contacts,
                                     m.collider_velocities, m.inc_offsets, m.inc_slot, b.slots, m.diagonal],
                             outputs=[b.rhs, b.jacobi_increment, b.vertex_energy, b.residual_sq])

    def _lanes(self) -> int:
        # threads per tile: a CUDA block shares the reduction; on the CPU one thread sums the tile
        # (more would each walk it)
        return self.kernels.reductions.REDUCTION_BLOCK if self.model.device.is_cuda else 1

    def _reduce(self) -> None:
        """Block partials of the latest evaluation's objective and squared gradient norm."""
        g, b, lanes = self.kernels, self.buffers, self._lanes()
        self.launches.launch("constraint sums", g.reductions.block_sums, (b.constraint_blocks, lanes), block_dim=lanes,
                             inputs=[b.constraint_energy, 0], outputs=[b.energy_partials])
        self.launches.launch("vertex sums", g.reductions.block_sums_pair, (b.vertex_blocks, lanes), block_dim=lanes,
                             inputs=[b.vertex_energy, b.residual_sq, b.constraint_blocks],
                             outputs=[b.energy_partials, b.residual_partials])

    def _objective_into(self, slot: int) -> None:
        """sched[slot] = objective of the latest evaluation."""
        b, lanes = self.buffers, self._lanes()
        self._reduce()
        self.launches.launch("objective", self.kernels.reductions.energy_total, (1, lanes), block_dim=lanes,
                             inputs=[b.energy_partials, slot], outputs=[b.sched])

    def _first_iterate(self, state_in: State, control: Control, dt: float) -> None:
        """Of the prediction (in iterates[0], contact resolved) and the shifted start (each
        component moved by the correction of its resting held vertices, or lifted rigidly out of
        the collider at an impact: kernels/global_step.shifted_start), keep the one with the lower
        objective as the first iterate, evaluated (only the prediction without colliders or gravity)."""
        m, g, b = self.model, self.kernels, self.buffers
        cur, prev = b.iterates
        if m.collider_count and any(m.gravity):
            self._evaluate(cur, state_in.q, control, dt)
            self._objective_into(g.layout.SCHED_PREDICTION_ENERGY)
            gap = m.types.Real(RESTING_GAP * dt * dt * float(np.linalg.norm(m.gravity)))
            self.launches.launch("held shift", g.first_iterate.held_shift, m.component_count,
                                 inputs=[m.component_offsets, m.component_vertices, b.prediction, state_in.q,
                                         b.contacts, cur, m.types.Vec3(*(np.asarray(m.gravity) * dt * dt)), gap],
                                 outputs=[b.component_shift, b.component_lift])
            self.launches.launch("shifted start", g.first_iterate.shifted_start, m.particle_count,
                                 inputs=[b.prediction, m.pinned, b.contacts, m.vertex_component, b.component_shift,
                                         b.component_lift, m.types.Real(self._squash_depth), cur],
                                 outputs=[b.shifted_start])
            self._evaluate(b.shifted_start, state_in.q, control, dt)
            self._objective_into(g.layout.SCHED_SHIFTED_ENERGY)
            self.launches.launch("pick start", g.first_iterate.pick_start, m.particle_count,
                                 inputs=[b.shifted_start, b.sched, b.contacts], outputs=[cur, prev])
        self._evaluate(cur, state_in.q, control, dt)

    def _check(self, q: wp.array) -> None:
        """Convergence check of iterate q (block reductions, guard, best iterate, stop test)."""
        g, b, n, lanes = self.kernels, self.buffers, self.model.particle_count, self._lanes()
        self._reduce()
        self.launches.launch("check", g.convergence.check, (1, lanes), block_dim=lanes,
                             inputs=[b.energy_partials, b.residual_partials, b.params],
                             outputs=[b.sched, b.energy_history, b.gradient_history, b.running])
        self.launches.launch("keep best", g.convergence.keep_best, n, inputs=[q, b.sched], outputs=[b.best])

    # -- the loop -------------------------------------------------------------------------
    def _loop(self, state_in: State, state_out: State, control: Control, dt: float, run: _Run,
              timers: dict | None) -> None:
        """Every launch of one step, in order (run eagerly, or captured into one graph)."""
        m, g, b = self.model, self.kernels, self.buffers
        step = run.step
        cur, prev = b.iterates
        clock = time.perf_counter
        # the solver's own steps are accelerated, not the tuning's probe runs
        anderson = self.anderson if step is self.global_step else None

        def iteration() -> None:
            nonlocal cur, prev
            t0 = clock()
            if run.coarse:
                self.coarse_correction.apply(cur, b.jacobi_increment, b.contacts.state, dt)
            # Anderson mixes the plain iterates in place of the Chebyshev weights (kernels/anderson.py)
            chebyshev = step.chebyshev and anderson is None
            self.launches.launch("schedule", g.combine.chebyshev_schedule, 1,
                                 inputs=[self._options.delay, int(chebyshev)], outputs=[b.sched])
            step.solve(b.rhs, b.jacobi_increment, b.contacts.state)
            self._combine(cur, prev, state_in.q, dt, step)
            cur, prev = prev, cur
            if anderson is not None:
                anderson.mix(prev, cur, b.jacobi_increment, b.contacts.state, b.sched)
            t1 = clock()
            self._evaluate(cur, state_in.q, control, dt)
            if anderson is not None:
                anderson.safeguard(cur, lambda q: self._evaluate(q, state_in.q, control, dt), b.constraint_energy,
                                   b.vertex_energy)
            if timers is not None:
                timers["global"] += t1 - t0
                timers["local"] += clock() - t1

        wp.launch(g.prediction.predict, m.particle_count, device=m.device,
                  inputs=[state_in.q, state_in.v, m.pinned, control.pin_targets, m.types.Vec3(*m.gravity),
                          m.types.Real(dt)],
                  outputs=[b.prediction, cur, prev, b.contacts.state])
        self._contact(cur, prev, state_in.q, dt)
        wp.launch(g.prediction.reset_schedule, 1, device=m.device, inputs=[b.params], outputs=[b.sched, b.running])
        self._first_iterate(state_in, control, dt)
        self._check(cur)
        if anderson is not None:
            anderson.start(b.constraint_energy, b.vertex_energy)
        if run.tolerance is None:
            for k in range(1, run.iterations + 1):
                iteration()
                if k % run.check_every == 0 or k == run.iterations:
                    self._check(cur)
        else:
            start = (cur, prev)

            def body() -> None:
                nonlocal cur, prev
                for _ in range(run.check_every):
                    iteration()
                self._check(cur)
                if (cur, prev) != start:  # odd count: swap contents so the buffers keep their roles
                    wp.launch(g.combine.swap, m.particle_count, device=m.device, inputs=[cur, prev])
                    cur, prev = start

            wp.capture_while(b.running, body)
        wp.launch(g.finish.finish_step, m.particle_count, device=m.device,
                  inputs=[state_in.q, cur, b.best, b.params, b.sched,
                          m.types.Real(math.exp(-m.damping * dt)), m.types.Real(1.0 / dt)],
                  outputs=[state_out.q, state_out.v])

    def _run(self, state_in: State, state_out: State, control: Control, dt: float, run: _Run) -> StepStats:
        m, g, b = self.model, self.kernels.layout, self.buffers
        checks = self._checks_needed(run.iterations, run.check_every)
        if checks > b.history_capacity:
            self._allocate(checks)
            b = self.buffers
        run.step.prepare(m, dt)  # factorise outside the timed region
        if run.coarse:
            self.coarse_correction.prepare()
        window = -(-self._options.guard_window // run.check_every)
        back = -(-GUARD_BACK // run.check_every)
        floor = SLACK if m.collider_count else LATE_RISE_FLOOR
        limit = run.iterations if run.tolerance is None else checks * run.check_every - run.check_every
        values = np.zeros(g.PARAM_SIZE)
        values[[g.PARAM_RHO, g.PARAM_GAMMA, g.PARAM_TOLERANCE, g.PARAM_MAX_ITERATIONS, g.PARAM_WINDOW,
                g.PARAM_GUARD, g.PARAM_MAX_RESTARTS, g.PARAM_SLACK, g.PARAM_FORCE_SCALE,
                g.PARAM_ENERGY_SCALE, g.PARAM_BACK, g.PARAM_RISE_FLOOR]] = [
            run.rho, run.gamma, run.tolerance or 0.0, limit, window, float(run.guard), MAX_RESTARTS,
            SLACK, self._weight, 0.5 * m.masses.sum() * dt * dt * float(np.dot(m.gravity, m.gravity)), back, floor]
        b.params.assign(values)
        wp.synchronize_device(m.device)
        start = time.perf_counter()
        graph = None
        if run.graph:
            key = (m.version, state_in.q.ptr, state_in.v.ptr, state_out.q.ptr, state_out.v.ptr,
                   control.pin_targets.ptr, control.attachment_targets.ptr, dt, run)
            graph = self.graphs.get(key)
            # captured the second time the same states come: a caller making fresh states for
            # every step would pay a capture each time and never replay it (spot: +30 % per step)
            if graph is None and self.graphs.seen_before(key):
                with wp.ScopedCapture(device=m.device) as capture:
                    self._loop(state_in, state_out, control, dt, run, None)
                graph = capture.graph
                self.graphs.put(key, graph)
        timers = None if m.device.is_cuda or run.graph else {"local": 0.0, "global": 0.0}
        if graph is not None:
            wp.capture_launch(graph)
        else:
            self._loop(state_in, state_out, control, dt, run, timers)
        wp.synchronize_device(m.device)
        total_ms = 1e3 * (time.perf_counter() - start)
        sched = b.sched.numpy().astype(np.float64)
        stats = self._statistics(sched, run, total_ms, timers)
        if run.history:
            count = min(int(sched[g.SCHED_CHECKS]), b.history_capacity)
            stats.energy = b.energy_history.numpy()[:count].astype(np.float64).tolist()
            stats.gradient_norm = b.gradient_history.numpy()[:count].astype(np.float64).tolist()
        return stats

    def _statistics(self, sched: np.ndarray, run: _Run, total_ms: float, timers: dict | None) -> StepStats:
        g = self.kernels.layout
        iterations = int(sched[g.SCHED_ITERATION])
        fell_back = bool(sched[g.SCHED_FELL_BACK])
        energy = sched[g.SCHED_BEST_ENERGY] if fell_back else sched[g.SCHED_ENERGY]
        gradient = sched[g.SCHED_BEST_GRADIENT] if fell_back else sched[g.SCHED_GRADIENT]
        g0 = sched[g.SCHED_START_GRADIENT]
        ratio = float(gradient / g0) if g0 > 0 else 0.0
        scale = max(g0, self._weight)
        settled = gradient <= (run.tolerance or CONVERGED_RATIO) * scale if scale > 0 else True
        reason, failed = None, False
        if sched[g.SCHED_SANITIZED]:
            reason = "non-finite positions or velocities were replaced by the start of the step (zero velocity)"
            failed = True
        elif fell_back:
            # a broken iteration fails the step; one that only ran past its best iterate (a late
            # divergence, a last iterate above the best) ends on that best iterate, unconverged
            best = int(sched[g.SCHED_BEST_ITERATION])
            if sched[g.SCHED_GAVE_UP]:
                why, failed = f"the divergence guard gave up after {int(sched[g.SCHED_RESTARTS])} restarts", True
            elif sched[g.SCHED_FIRST_NONFINITE] >= 0 and not math.isfinite(sched[g.SCHED_ENERGY]):
                why = f"the objective became non-finite at iteration {int(sched[g.SCHED_FIRST_NONFINITE])}"
                failed = True
            elif sched[g.SCHED_RESTART_PENDING]:
                why = "the objective was diverging when the iterations ran out"
            else:
                why = f"the objective ended at {sched[g.SCHED_ENERGY]:.6g} J, above the best by more than {SLACK:g}"
            reason = f"{why}; kept the best iterate (iteration {best}, objective {energy:.6g} J)"
        return StepStats(
            method=self.method, iterations=iterations, objective=float(energy), gradient_ratio=ratio,
            rho=float(sched[g.SCHED_RHO]), gamma=float(sched[g.SCHED_GAMMA]),
            restarts=int(sched[g.SCHED_RESTARTS]),
            local_ms=None if timers is None else 1e3 * timers["local"],
            global_ms=None if timers is None else 1e3 * timers["global"],
            total_ms=total_ms, converged=reason is None and bool(settled),
            failed=failed, reason=reason,
        )

    # -- the step -------------------------------------------------------------------------
    def step(self, state_in: State, state_out: State, control: Control | None, dt: float) -> StepStats:
        """Advance one implicit-Euler step of ``dt`` seconds from state_in into state_out.

        Returns the step's StepStats; state_out never receives a non-finite value (see
        StepStats.failed / reason)."""
        dt = options.time_step(dt)
        if state_in is state_out:
            raise FrepdInputError("state_in and state_out must be different State objects")
        control = control if control is not None else self._default_control()
        rho, gamma = self.parameters(dt)
        o = self._options
        run = _Run(self.global_step, rho, gamma, o.iteration_limit, o.check_every, o.tolerance, o.guard,
                   o.history, o.use_graph and self.global_step.capturable, self._coarse_for(self.global_step))
        return self._run(state_in, state_out, control, dt, run)

    def _coarse_for(self, step: GlobalStep) -> bool:
        """Whether steps of this global step take the coarse correction (the Jacobi-type ones;
        the reduced steps solve the global step exactly or by CG already; not yet for shells)."""
        return self._options.coarse_for(step, self._shells)

    def _default_control(self) -> Control:
        if self._control is None:
            self._control = self.model.control()
        return self._control

    # -- parameters -----------------------------------------------------------------------
    def spectrum(self, dt: float) -> tuple[float, float]:
        """(μmin, μmax) of D⁻¹A over the free vertices (Lanczos on the model's device,
        parameters.jacobi_spectrum), cached per model version and dt."""
        dt = options.time_step(dt)
        key = (self.model.version, dt)
        if key not in self._spectra:
            self._spectra = {k: v for k, v in self._spectra.items() if k[0] == self.model.version}
            A = self.model.internal_system_matrix(dt)  # the spectrum does not depend on the order
            free = np.flatnonzero(~self.model.internal_pinned_mask)
            self._spectra[key] = params.jacobi_spectrum(A[free][:, free], self.model.device)
        return self._spectra[key]

    def parameters(self, dt: float) -> tuple[float, float]:
        """(ρ, γ) used for steps of ``dt``: the given values, or tuned ones (cached by the solver
        per model version, dt and every setting the tuning depends on, and on disk: see
        solvers/pd/tuning_cache.py; ``FREPD_CACHE_DIR=""`` turns the disk cache off)."""
        tuning = self.tuning(dt)
        return tuning.rho, tuning.gamma

    def tuning(self, dt: float) -> Tuning:
        """The Tuning behind :meth:`parameters` (rule, spectrum, candidates, scores, time, and
        whether it was read from the disk cache)."""
        dt = options.time_step(dt)
        o = self._options
        settings = tuning_inputs(o, dt, self._shells)
        key = (self.model.version, tuple(sorted(settings.items())))
        if key not in self._tunings:
            self._tunings = {k: v for k, v in self._tunings.items() if k[0] == self.model.version}
            probe_work = probe_cost(self.model.constraint_count, o.probe_iterations)
            tuning = tuning_cache.cached(self.model, settings, lambda: tune(
                o.tuning_kind, lambda r, g, name: self._probe(dt, r, g, name), lambda: self.spectrum(dt),
                o.rho, o.gamma, o.iteration_limit, probe_work, self.model.collider_count > 0))
            if tuning.spectrum is not None:  # a cached tuning spares the Lanczos run too
                self._spectra.setdefault((self.model.version, dt), tuple(tuning.spectrum))
            self._tunings[key] = tuning
        return self._tunings[key]

    def _probe(self, dt: float, rho: float, gamma: float, method: str) -> tuple[np.ndarray, np.ndarray]:
        """One step from the probe deformation, every iterate checked: (energy, gradient) histories."""
        m = self.model
        if method not in self._probe_steps:
            self._probe_steps[method] = GLOBAL_STEPS[method](self._options.cg_iterations)
        probe_step = self._probe_steps[method]
        run = _Run(probe_step, rho, gamma, self._options.probe_iterations, 1, None, False, True, False,
                   self._coarse_for(probe_step))
        stats = self._run(m.state(params.probe_positions(m.rest_positions)), m.state(), m.control(), dt, run)
        return np.asarray(stats.energy), np.asarray(stats.gradient_norm)
