"""The PD step (Bouaziz et al. 2014) in three phases: begin (prediction, contact, first iterate),
iterate (the local/global iterations with a convergence check every ``check_every``, a fixed
count or a tolerance stop), end (the best or last iterate, velocities, the step's statistics read
back in one small transfer). The kernels are in solvers/pd/kernels, one module per job."""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import numpy as np
import warp as wp

from frepd.errors import FrepdInputError
from frepd.physics.model import Control, Model, State
from frepd.solvers import parameters as params
from frepd.solvers.pd import options, tuning_cache
from frepd.solvers.pd.anderson import Anderson
from frepd.solvers.pd.buffers import StepBuffers
from frepd.solvers.pd.coarse import CoarseCorrection
from frepd.solvers.pd.iteration import IterationLaunches
from frepd.solvers.pd.kernels import step_kernels
from frepd.solvers.pd.launches import CAPTURE_LOCK, GraphCache, RecordedLaunches
from frepd.solvers.pd.options import SolverOptions
from frepd.solvers.pd.plan import StepPlan, pack_parameters
from frepd.solvers.pd.stats import StepStats, step_stats
from frepd.solvers.pd.steps import GLOBAL_STEPS, GlobalStep
from frepd.solvers.pd.tuning import Tuning, probe_cost, tune, tuning_inputs


class PDSolver:
    """Implicit-Euler steps of ``model`` by Projective Dynamics: local/global iterations with the
    global step, tuning and accelerations that ``options`` sets (docs/design.md, "Method").

    Args:
        model: the Model to simulate.
        options: a :class:`SolverOptions`, or the name of the global step (``METHODS``).
        iterations: iterations per step (overrides ``options.iterations`` when given).
        **settings: further SolverOptions fields by name (``rho=0.9``, ``tolerance=1e-3`` ...),
            applied on top of ``options``.

    Raises FrepdInputError for a bad setting. :meth:`step` advances one step; :meth:`parameters`
    gives the (ρ, γ) it uses, tuned when "auto" and cached in memory and on disk
    (``$FREPD_CACHE_DIR``, else ``$XDG_CACHE_HOME/frepd`` or ``~/.cache/frepd``;
    ``FREPD_CACHE_DIR=""`` turns the disk cache off). With ``use_graph`` a combination of states,
    control, dt and model version is captured the second time it comes and replayed after that;
    StepStats' local/global split is timed only without a graph, on the CPU."""

    def __init__(self, model: Model, options: SolverOptions | str | None = None, iterations: int | None = None,
                 **settings):
        if isinstance(options, SolverOptions):
            given = {"iterations": iterations, **settings} if iterations is not None else settings
            options = dataclasses.replace(options, **given) if given else options
        else:
            options = SolverOptions.build(**{"method": options, "iterations": iterations, **settings})
        self.model = model
        self._options = options
        self.global_step = options.step_type(options.cg_iterations)
        self.kernels = step_kernels(model.precision)
        self.launches = RecordedLaunches(model.device)
        self.jobs = IterationLaunches(model, self.kernels, self.launches)
        self.coarse_correction = CoarseCorrection(model, self.launches)
        self.graphs = GraphCache()
        self._tunings: dict = {}
        self._spectra: dict = {}
        self._probe_steps: dict[str, GlobalStep] = {}
        self._control: Control | None = None
        self._shells = model.group("membrane") is not None
        self._weight = float(np.linalg.norm(model.masses) * np.linalg.norm(model.gravity))  # ‖(m_i g)‖, N
        self._allocate(options.iterations + 1)  # a fixed-count step checked at every iteration
        self.anderson = (Anderson(model, self.launches, options.anderson, self.global_step.relaxed)
                         if options.anderson else None)

    # -- settings -------------------------------------------------------------------------
    @property
    def options(self) -> SolverOptions:
        """The solver's settings (make a new solver to change the method, the CG iterations or
        Anderson's window)."""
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

    def _allocate(self, history_capacity: int) -> None:
        self.buffers = StepBuffers(self.model, history_capacity)
        self.jobs.use(self.buffers)
        self.graphs.clear()  # captured against the old buffers

    # -- the step -------------------------------------------------------------------------
    def step(self, state_in: State, state_out: State, control: Control | None, dt: float) -> StepStats:
        """Advance one implicit-Euler step of ``dt`` seconds from ``state_in`` into ``state_out``
        (different States; ``control`` None: the model's default pins and attachments).

        Returns the step's StepStats; state_out never receives a non-finite value (see
        StepStats.failed / reason)."""
        dt = options.time_step(dt)
        if state_in is state_out:
            raise FrepdInputError("state_in and state_out must be different State objects")
        control = control if control is not None else self._default_control()
        rho, gamma = self.parameters(dt)
        o = self._options
        plan = StepPlan(self.global_step, rho, gamma, o.iteration_limit, o.check_every, o.tolerance, o.guard,
                        o.history, o.use_graph and self.global_step.capturable, self._coarse_for(self.global_step))
        return self._run(state_in, state_out, control, dt, plan)

    def _run(self, state_in: State, state_out: State, control: Control, dt: float, plan: StepPlan) -> StepStats:
        """One step as ``plan`` says: set up, the launches (replayed from a graph or eager), stats."""
        m = self.model
        if plan.checks() > self.buffers.history_capacity:
            self._allocate(plan.checks())
        plan.step.prepare(m, dt)  # factorise outside the timed region
        self.jobs.surface_contact.maintain()
        if plan.coarse:
            self.coarse_correction.prepare()
        self.buffers.params.assign(pack_parameters(plan, m, self._weight, self._options.guard_window, dt,
                                                   self.kernels.layout))
        wp.synchronize_device(m.device)
        start = time.perf_counter()
        graph = self._cached_graph(state_in, state_out, control, dt, plan) if plan.graph else None
        timers = None if m.device.is_cuda or plan.graph else {"local": 0.0, "global": 0.0}
        if graph is not None:
            wp.capture_launch(graph)
        else:
            self._launch_step(state_in, state_out, control, dt, plan, timers)
        wp.synchronize_device(m.device)
        return self._read_stats(plan, 1e3 * (time.perf_counter() - start), timers)

    def _cached_graph(self, state_in: State, state_out: State, control: Control, dt: float, plan: StepPlan):
        """The captured graph of this step, or None while it is not captured yet. A combination is
        captured the second time it comes: a caller making fresh states for every step would pay
        a capture each time and never replay it."""
        m = self.model
        key = (m.version, state_in.q.ptr, state_in.v.ptr, state_out.q.ptr, state_out.v.ptr,
               control.pin_targets.ptr, control.attachment_targets.ptr, dt, plan)
        graph = self.graphs.get(key)
        if graph is None and self.graphs.seen_before(key):
            with CAPTURE_LOCK, wp.ScopedCapture(device=m.device) as capture:
                self._launch_step(state_in, state_out, control, dt, plan, None)
            graph = capture.graph
            self.graphs.put(key, graph)
        return graph

    def _read_stats(self, plan: StepPlan, total_ms: float, timers: dict | None) -> StepStats:
        """The step's StepStats from the device's status (and histories when the plan keeps them)."""
        b, layout = self.buffers, self.kernels.layout
        sched = b.sched.numpy().astype(np.float64)
        stats = step_stats(sched, layout, plan, self.method, self._weight, total_ms, timers)
        stats.contact = self.jobs.surface_contact.read_summary()
        if plan.history:
            count = min(int(sched[layout.SCHED_CHECKS]), b.history_capacity)
            stats.energy = b.energy_history.numpy()[:count].astype(np.float64).tolist()
            stats.gradient_norm = b.gradient_history.numpy()[:count].astype(np.float64).tolist()
        return stats

    # -- the phases of a step -------------------------------------------------------------
    def _launch_step(self, state_in: State, state_out: State, control: Control, dt: float, plan: StepPlan,
                     timers: dict | None) -> None:
        """Every launch of one step, in order (run eagerly, or captured into one graph)."""
        self._begin(state_in, control, dt, plan)
        last = self._iterate(state_in, control, dt, plan, timers)
        self._end(state_in, state_out, last, dt)

    def _begin(self, state_in: State, control: Control, dt: float, plan: StepPlan) -> None:
        """Prediction, its contact, the first iterate (evaluated and checked) in iterates[0]."""
        m, k, b = self.model, self.kernels, self.buffers
        cur, prev = b.iterates
        wp.launch(k.prediction.predict, m.particle_count, device=m.device,
                  inputs=[state_in.q, state_in.v, m.pinned, control.pin_targets, m.types.Vec3(*m.gravity),
                          m.types.Real(dt)],
                  outputs=[b.prediction, cur, prev, b.contacts.state])
        self.jobs.contact(cur, prev, state_in.q, dt)
        self.jobs.surface_contact.begin(state_in.q)
        wp.launch(k.prediction.reset_schedule, 1, device=m.device, inputs=[b.params], outputs=[b.sched, b.running])
        self.jobs.first_iterate(state_in, control, dt)
        self.jobs.check(cur)
        anderson = self._anderson_for(plan.step)
        if anderson is not None:
            anderson.start(b.constraint_energy, b.vertex_energy)

    def _iterate(self, state_in: State, control: Control, dt: float, plan: StepPlan,
                 timers: dict | None) -> wp.array:
        """The recorded iterations: a fixed count with a check every ``check_every`` and after the
        last, or with a tolerance a device-side loop (``capture_while``) of ``check_every``
        iterations and a check. Returns the buffer that holds the last iterate."""
        iterates = tuple(self.buffers.iterates)
        if plan.tolerance is None:
            for k in range(1, plan.iterations + 1):
                iterates = self._iteration(iterates, state_in, control, dt, plan, timers)
                if k % plan.check_every == 0 or k == plan.iterations:
                    self.jobs.check(iterates[0])
            return iterates[0]
        wp.capture_while(self.buffers.running, functools.partial(
            self._checked_iterations, iterates, state_in, control, dt, plan, timers))
        return iterates[0]

    def _checked_iterations(self, iterates: tuple, state_in: State, control: Control, dt: float, plan: StepPlan,
                            timers: dict | None) -> None:
        """``check_every`` iterations and a check; with an odd count the two buffers' contents are
        swapped back, so the loop body keeps ``iterates``' roles."""
        current = iterates
        for _ in range(plan.check_every):
            current = self._iteration(current, state_in, control, dt, plan, timers)
        self.jobs.check(current[0])
        if current != iterates:
            m = self.model
            wp.launch(self.kernels.combine.swap, m.particle_count, device=m.device, inputs=list(current))

    def _iteration(self, iterates: tuple, state_in: State, control: Control, dt: float, plan: StepPlan,
                   timers: dict | None) -> tuple:
        """One local/global iteration from (current, previous) iterate; returns the new pair."""
        b, jobs, step = self.buffers, self.jobs, plan.step
        cur, prev = iterates
        anderson = self._anderson_for(step)
        t0 = time.perf_counter()
        if plan.coarse:
            self.coarse_correction.apply(cur, b.jacobi_increment, b.contacts.state, dt)
        chebyshev = step.chebyshev and anderson is None  # Anderson mixes in place of the Chebyshev weights
        self.launches.launch("schedule", self.kernels.combine.chebyshev_schedule, 1,
                             inputs=[self._options.delay, int(chebyshev)], outputs=[b.sched])
        step.solve(b.rhs, b.jacobi_increment, b.contacts.state)
        jobs.combine(cur, prev, state_in.q, dt, step)
        cur, prev = prev, cur
        if anderson is not None:
            anderson.mix(prev, cur, b.jacobi_increment, b.contacts.state, b.sched)
            jobs.surface_contact.clamp(cur)
        t1 = time.perf_counter()
        jobs.evaluate(cur, state_in.q, control, dt)
        if anderson is not None:
            anderson.safeguard(cur, lambda q: jobs.evaluate(q, state_in.q, control, dt), b.constraint_energy,
                               b.vertex_energy)
        if timers is not None:
            timers["global"] += t1 - t0
            timers["local"] += time.perf_counter() - t1
        return cur, prev

    def _end(self, state_in: State, state_out: State, last: wp.array, dt: float) -> None:
        """state_out from the last iterate, or the best one where the step ended above it."""
        m, b = self.model, self.buffers
        wp.launch(self.kernels.finish.finish_step, m.particle_count, device=m.device,
                  inputs=[state_in.q, last, b.best, b.params, b.sched,
                          m.types.Real(math.exp(-m.damping * dt)), m.types.Real(1.0 / dt)],
                  outputs=[state_out.q, state_out.v])
        self.jobs.surface_contact.summarize(state_out.q)

    def _anderson_for(self, step: GlobalStep) -> Anderson | None:
        """The solver's own steps are accelerated, not the tuning's probe runs."""
        return self.anderson if step is self.global_step else None

    def _coarse_for(self, step: GlobalStep) -> bool:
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
        plan = StepPlan(probe_step, rho, gamma, self._options.probe_iterations, 1, None, False, True, False,
                        self._coarse_for(probe_step))
        stats = self._run(m.state(params.probe_positions(m.rest_positions)), m.state(), m.control(), dt, plan)
        return np.asarray(stats.energy), np.asarray(stats.gradient_norm)
