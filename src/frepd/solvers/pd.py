"""Projective Dynamics solver (Bouaziz et al. 2014) with selectable global steps:
``jacobi`` (relaxed), ``chebyshev`` (Wang 2015), ``direct`` (prefactorised sparse LU),
``direct+chebyshev`` and ``cg`` (Warp's Jacobi-preconditioned conjugate gradients, warm-started)."""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import warp as wp

from frepd.errors import FrepdInputError
from frepd.physics.model import Control, Model, State
from frepd.precision import kernel_module
from frepd.solvers import parameters as params

METHODS = ("jacobi", "chebyshev", "direct", "direct+chebyshev", "cg")
REDUCED_METHODS = ("direct", "direct+chebyshev", "cg")  # they solve the pinned-eliminated system
REDUCTION_CHUNK = 256


@dataclass
class StepStats:
    """Statistics of one step. Energies in J, gradient norms in N, times in ms."""

    method: str
    iterations: int
    objective: float
    gradient_ratio: float
    rho: float
    gamma: float
    restarts: int
    local_ms: float | None
    global_ms: float | None
    total_ms: float
    energy: list[float] = field(default_factory=list)
    gradient_norm: list[float] = field(default_factory=list)

    def to_dict(self, history: bool = False) -> dict:
        d = asdict(self)
        if not history:
            d.pop("energy")
            d.pop("gradient_norm")
        return d


def _parameter(name: str, value) -> float | str:
    if value == "auto":
        return value
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise FrepdInputError(f"solver parameter '{name}' must be 'auto' or a number, got {value!r}") from None
    lo, hi = (0.0, 1.0) if name == "rho" else (0.0, 2.0)
    if not (lo <= v < hi) or (name == "gamma" and v == 0):
        raise FrepdInputError(f"solver parameter '{name}' must lie in [{lo}, {hi}), got {v}")
    return v


class PDSolver:
    """One implicit-Euler step per :meth:`step`, K local/global iterations each.

    ``rho``/``gamma`` are "auto" (eigenvalue bounds of D⁻¹A refined by pre-simulation, cached
    per model and time step) or numbers. ``guard`` restarts the Chebyshev sequence with a
    smaller ρ when the objective rises in each of ``guard_window`` consecutive iterations.
    ``tune_iterations`` is the horizon of the pre-simulation that picks ρ."""

    def __init__(self, model: Model, method: str = "chebyshev", iterations: int = 64, *,
                 rho="auto", gamma="auto", delay: int = 10, guard: bool = True, guard_window: int = 12,
                 cg_iterations: int = 10, tune_iterations: int | None = None, use_graph: bool = True):
        if method not in METHODS:
            raise FrepdInputError(f"unknown global step '{method}'; choose one of {', '.join(METHODS)}")
        if not isinstance(iterations, int) or iterations < 1:
            raise FrepdInputError(f"iterations must be a positive integer, got {iterations!r}")
        if delay < 0 or guard_window < 1 or cg_iterations < 1:
            raise FrepdInputError("delay must be >= 0, guard_window and cg_iterations >= 1")
        self.model = model
        self.method = method
        self.iterations = iterations
        self.rho = _parameter("rho", rho)
        self.gamma = _parameter("gamma", gamma)
        self.delay = delay
        self.guard = guard
        self.guard_window = guard_window
        self.cg_iterations = cg_iterations
        self.tune_iterations = tune_iterations or max(iterations, 200)
        self.use_graph = use_graph and model.device.is_cuda
        self.g = kernel_module("global_step", model.precision)
        self.c = kernel_module("constraints", model.precision)
        self.k_contact = kernel_module("contact", model.precision)
        self._linear_cache: dict = {}
        self._allocate(iterations)

    # -- buffers --------------------------------------------------------------------------
    def _allocate(self, iterations: int) -> None:
        m, t, dev = self.model, self.model.types, self.model.device
        n, nc = m.particle_count, max(m.constraint_count, 1)
        z = lambda count, dtype: wp.zeros(count, dtype=dtype, device=dev)  # noqa: E731
        self.s, self.q_hat, self.rhs = z(n, t.Vec3), z(n, t.Vec3), z(n, t.Vec3)
        self.buffers = [z(n, t.Vec3) for _ in range(3)]
        self.slots, self.constraint_energy = z(max(m.slot_count, 1), t.Vec3), z(nc, t.Real)
        self.vertex_energy, self.residual_sq = z(n, t.Real), z(n, t.Real)
        self.contact_state, self.contact_target, self.contact_free = z(n, wp.int32), z(n, t.Vec3), z(n, t.Vec3)
        self.chunks_c = (nc + REDUCTION_CHUNK - 1) // REDUCTION_CHUNK
        self.chunks_v = (n + REDUCTION_CHUNK - 1) // REDUCTION_CHUNK
        self.energy_partials = z(self.chunks_c + self.chunks_v, t.Real)
        self.residual_partials = z(self.chunks_v, t.Real)
        self._history_size = iterations + 1
        self.energy_history = z(iterations + 1, t.Real)
        self.gradient_history = z(iterations + 1, t.Real)
        self.sched = z(self.g.SCHED_SIZE, t.Real)
        self.params = z(2, t.Real)
        self._graphs: dict = {}  # captured against these buffers
        self._recorded: dict = {}

    def _launch(self, key: str, kernel, dim: int, inputs: list, outputs: list) -> None:
        """wp.launch through a recorded command: the iteration's launches repeat with few
        arguments changed, and setting only those costs ~2 µs on the CPU instead of ~20."""
        args = [*inputs, *outputs]
        entry = self._recorded.get(key)
        if entry is None:
            cmd = wp.launch(kernel, dim, inputs=inputs, outputs=outputs, device=self.model.device, record_cmd=True)
            entry = self._recorded[key] = (cmd, args)
        else:
            cmd, last = entry
            for i, (new, old) in enumerate(zip(args, last, strict=True)):
                arrays = isinstance(new, wp.array) or isinstance(old, wp.array)
                if new is not old and (arrays or new != old):
                    cmd.set_param_at_index(i, new)
                    last[i] = new
        entry[0].launch()

    # -- kernels of one iteration ---------------------------------------------------------
    def _local(self, q: wp.array, control: Control) -> None:
        m, c = self.model, self.c
        offset = 0
        for group in m.groups:
            d = m.device_groups[group.kind]
            where = [offset, m.slot_offsets[group.kind]]
            out = [self.slots, self.constraint_energy]
            if group.kind in ("strain", "volume"):
                mode = c.STRAIN if group.kind == "strain" else c.VOLUME
                self._launch(group.kind, c.project_tets, group.count, outputs=out,
                             inputs=[q, d["tets"], d["dm_inv"], d["weights"], d["limits"], mode, *where])
            elif group.kind == "membrane":
                self._launch(group.kind, c.project_triangles, group.count, outputs=out,
                             inputs=[q, d["tris"], d["dm_inv"], d["weights"], d["limits"], *where])
            elif group.kind == "bending":
                self._launch(group.kind, c.project_hinges, group.count, outputs=out,
                             inputs=[q, d["hinges"], d["coefficients"], d["rest"], d["weights"], *where])
            else:
                self._launch(group.kind, c.project_attachments, group.count, outputs=out,
                             inputs=[q, d["vertices"], control.attachment_targets, d["weights"], *where])
            offset += group.count

    def _residual(self, q: wp.array, control: Control, inv_dt2: float, k: int) -> None:
        m, g = self.model, self.g
        self._launch("residual", g.residual, m.particle_count,
                     inputs=[q, self.s, m.mass, inv_dt2, m.pinned, control.pin_targets,
                             self.contact_state, self.contact_target, self.contact_free,
                             m.inc_offsets, m.inc_slot, self.slots, m.row_offsets, m.columns, m.values, m.diagonal,
                             int(self.method in REDUCED_METHODS)],
                     outputs=[self.rhs, self.q_hat, self.vertex_energy, self.residual_sq])
        self._launch("constraint sums", g.partial_sums, self.chunks_c,
                     inputs=[self.constraint_energy, m.constraint_count, REDUCTION_CHUNK, 0],
                     outputs=[self.energy_partials])
        self._launch("vertex sums", g.partial_sums_pair, self.chunks_v,
                     inputs=[self.vertex_energy, self.residual_sq, m.particle_count, REDUCTION_CHUNK, self.chunks_c],
                     outputs=[self.energy_partials, self.residual_partials])
        self._launch("totals", g.record_totals, 1, inputs=[self.energy_partials, self.residual_partials, k],
                     outputs=[self.energy_history, self.gradient_history])

    def _contact(self, q: wp.array, q_previous: wp.array, q_start: wp.array) -> None:
        m = self.model
        if m.collider_count:
            self._launch("contact", self.k_contact.resolve_contacts, m.particle_count,
                         inputs=[q, q_previous, q_start, m.pinned, m.collider_kinds, m.collider_positions,
                                 m.collider_rotations, m.collider_sizes, m.collider_frictions, m.collider_meshes,
                                 int(self.method not in REDUCED_METHODS), self.contact_free],
                         outputs=[self.contact_state, self.contact_target])

    # -- linear solves of the global step -------------------------------------------------
    def _linear_system(self, dt: float) -> dict:
        """A_ff (free vertices) factorised, and the pinned-eliminated A' as Warp BSR; cached
        until dt, the pins or the weights change."""
        key = (dt, self.model.version)
        if key not in self._linear_cache:
            m = self.model
            A = m.system_matrix(dt)
            free = m.free_indices
            entry = {"A_ff": A[free][:, free].tocsc()}
            if self.method.startswith("direct"):
                t0 = time.perf_counter()
                entry["lu"] = spla.splu(entry["A_ff"], permc_spec="MMD_AT_PLUS_A")
                entry["factor_ms"] = 1e3 * (time.perf_counter() - t0)
            if self.method == "cg":
                import warp.sparse as wps

                pinned = m.pinned_mask
                keep = sp.diags((~pinned).astype(float))
                Ared = (keep @ A @ keep + sp.diags(pinned.astype(float))).tocoo()
                t = m.types
                blocks = Ared.data[:, None, None] * np.eye(3)[None]
                from warp.optim.linear import preconditioner

                entry["bsr"] = wps.bsr_from_triplets(
                    m.particle_count, m.particle_count,
                    wp.array(Ared.row.astype(np.int32), dtype=wp.int32, device=m.device),
                    wp.array(Ared.col.astype(np.int32), dtype=wp.int32, device=m.device),
                    wp.array(blocks, dtype=t.Mat33, device=m.device))
                entry["preconditioner"] = preconditioner(entry["bsr"], "diag")
            self._linear_cache = {key: entry}
        return self._linear_cache[key]

    def _global_solve(self, q: wp.array, linear: dict) -> None:
        """Replace the Jacobi point in q_hat by the exact (direct) or CG solution."""
        if self.method.startswith("direct"):
            free = self.model.free_indices
            x = self.q_hat.numpy()
            x[free] = linear["lu"].solve(self.rhs.numpy()[free].astype(np.float64))
            self.q_hat.assign(x)
        elif self.method == "cg":
            from warp.optim.linear import cg

            wp.copy(self.q_hat, q)
            cg(linear["bsr"], self.rhs, self.q_hat, tol=1e-12, maxiter=self.cg_iterations,
               M=linear["preconditioner"], check_every=0, use_cuda_graph=False)

    # -- the step -------------------------------------------------------------------------
    def _iterate(self, state_in: State, control: Control, dt: float, iterations: int,
                 guard: bool, timers: dict | None) -> wp.array:
        """K iterations of one step; returns the buffer holding q_{t+1} (before finish)."""
        m, g, R = self.model, self.g, self.model.types.Real
        inv_dt2 = 1.0 / (dt * dt)
        linear = self._linear_system(dt) if self.method in REDUCED_METHODS else None
        chebyshev = int(self.method in ("chebyshev", "direct+chebyshev"))
        relax = int(self.method in ("jacobi", "chebyshev"))
        t = m.types
        b = self.buffers
        wp.launch(g.predict, m.particle_count, device=m.device,
                  inputs=[state_in.q, state_in.v, m.pinned, control.pin_targets,
                          t.Vec3(*m.gravity), R(dt)], outputs=[self.s, b[0], self.contact_state])
        self._contact(b[0], b[0], state_in.q)
        wp.launch(g.reset_schedule, 1, device=m.device, inputs=[self.params], outputs=[self.sched])
        prev = cur = 0
        clock = time.perf_counter
        for k in range(iterations + 1):
            t0 = clock()
            self._local(b[cur], control)
            t1 = clock()
            self._residual(b[cur], control, inv_dt2, k)
            if k == iterations:
                break
            self._launch("schedule", g.chebyshev_schedule, 1,
                         inputs=[k, self.delay, self.guard_window, int(guard and chebyshev), chebyshev,
                                 self.energy_history],
                         outputs=[self.sched])
            if linear is not None:
                self._global_solve(b[cur], linear)
            nxt = next(i for i in range(3) if i not in (prev, cur))
            self._launch("combine", g.combine, m.particle_count,
                         inputs=[b[prev], b[cur], self.q_hat, self.sched, relax], outputs=[b[nxt]])
            self._contact(b[nxt], b[cur], state_in.q)
            prev, cur = cur, nxt
            if timers is not None:
                t2 = clock()
                timers["local"] += t1 - t0
                timers["global"] += t2 - t1
        return b[cur]

    def _ensure_history(self, iterations: int) -> None:
        if iterations + 1 > self._history_size:
            self._allocate(iterations)

    def _run(self, state_in: State, state_out: State, control: Control, dt: float, rho: float,
             gamma: float, iterations: int, guard: bool, graph_ok: bool = True) -> StepStats:
        m = self.model
        self._ensure_history(iterations)
        if self.method in REDUCED_METHODS:
            self._linear_system(dt)  # factorise outside the timed region
        self.params.assign(np.array([rho, gamma]))
        wp.synchronize_device(m.device)
        start = time.perf_counter()
        timers = None if m.device.is_cuda else {"local": 0.0, "global": 0.0}
        damping = math.exp(-m.damping * dt)
        key = (state_in.q.ptr, state_in.v.ptr, state_out.q.ptr, control.pin_targets.ptr,
               control.attachment_targets.ptr, dt, iterations, guard)
        if graph_ok and self.use_graph and self.method in ("jacobi", "chebyshev"):
            graph = self._graphs.get(key)
            if graph is None:
                with wp.ScopedCapture(device=m.device) as capture:
                    self._step_kernels(state_in, state_out, control, dt, iterations, guard, damping, None)
                graph = self._graphs[key] = capture.graph
            wp.capture_launch(graph)
        else:
            self._step_kernels(state_in, state_out, control, dt, iterations, guard, damping, timers)
        wp.synchronize_device(m.device)
        total_ms = 1e3 * (time.perf_counter() - start)
        energy = self.energy_history.numpy()[: iterations + 1].astype(np.float64)
        grad = self.gradient_history.numpy()[: iterations + 1].astype(np.float64)
        sched = self.sched.numpy().astype(np.float64)
        return StepStats(
            method=self.method, iterations=iterations, objective=float(energy[-1]),
            gradient_ratio=float(grad[-1] / grad[0]) if grad[0] > 0 else 0.0,
            rho=float(sched[self.g.SCHED_RHO]), gamma=float(gamma),
            restarts=int(sched[self.g.SCHED_RESTARTS]),
            local_ms=None if timers is None else 1e3 * timers["local"],
            global_ms=None if timers is None else 1e3 * timers["global"],
            total_ms=total_ms, energy=energy.tolist(), gradient_norm=grad.tolist(),
        )

    def _step_kernels(self, state_in, state_out, control, dt, iterations, guard, damping, timers) -> None:
        m = self.model
        q_end = self._iterate(state_in, control, dt, iterations, guard, timers)
        wp.launch(self.g.finish_step, m.particle_count, device=m.device,
                  inputs=[state_in.q, q_end, m.types.Real(damping), m.types.Real(1.0 / dt)],
                  outputs=[state_out.q, state_out.v])

    def step(self, state_in: State, state_out: State, control: Control | None, dt: float) -> StepStats:
        """Advance one implicit-Euler step of ``dt`` seconds from state_in into state_out."""
        if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
            raise FrepdInputError(f"time step dt must be a positive finite number of seconds, got {dt!r}")
        if state_in is state_out:
            raise FrepdInputError("state_in and state_out must be different State objects")
        control = control if control is not None else self._default_control()
        rho, gamma = self.parameters(dt)
        return self._run(state_in, state_out, control, float(dt), rho, gamma, self.iterations, self.guard)

    def _default_control(self) -> Control:
        if not hasattr(self, "_control"):
            self._control = self.model.control()
        return self._control

    # -- parameters -----------------------------------------------------------------------
    def spectrum(self, dt: float) -> tuple[float, float]:
        """(μmin, μmax) of D⁻¹A over the free vertices, cached per model version and dt."""
        cache = self.model.__dict__.setdefault("_spectrum_cache", {})
        key = (dt, self.model.version)
        if key not in cache:
            A = self.model.system_matrix(dt)
            free = self.model.free_indices
            cache[key] = params.jacobi_spectrum(A[free][:, free])
        return cache[key]

    def parameters(self, dt: float) -> tuple[float, float]:
        """(ρ, γ) used for steps of ``dt``: the given values, or tuned ones (cached per model)."""
        if self.method in ("direct", "cg"):
            return 0.0, 1.0
        cache = self.model.__dict__.setdefault("_parameter_cache", {})
        key = (self.method, dt, self.model.version, self.tune_iterations, self.rho, self.gamma)
        if key not in cache:
            cache[key] = self._tune(dt)
        return cache[key]

    def _probe(self, dt: float, rho: float, gamma: float) -> StepStats:
        m = self.model
        probe = m.state(params.probe_positions(m.rest_positions))
        out = m.state()
        return self._run(probe, out, m.control(), dt, rho, gamma, self.tune_iterations, guard=False,
                         graph_ok=False)

    def _tune(self, dt: float) -> tuple[float, float]:
        t0 = time.perf_counter()
        if self.method == "direct+chebyshev":
            gamma = 1.0
            if self.rho != "auto":
                return float(self.rho), gamma
            saved, self.method = self.method, "direct"
            try:
                g = np.asarray(self._probe(dt, 0.0, 1.0).gradient_norm)
            finally:
                self.method = saved
            tail = g[-10:]
            ratio = (tail[-1] / tail[0]) ** (1.0 / (len(tail) - 1)) if tail[0] > 0 and tail[-1] > 0 else 0.9
            candidates = params.rho_candidates(float(np.clip(ratio, 0.0, 0.9999)), 5)
        else:
            mu_min, mu_max = self.spectrum(dt)
            rho_lin, gamma_opt = params.linear_optimum(mu_min, mu_max)
            gamma = gamma_opt if self.gamma == "auto" else float(self.gamma)
            if self.method == "jacobi":
                return 0.0, gamma
            if self.rho != "auto":
                return float(self.rho), gamma
            candidates = params.rho_candidates(rho_lin)
        histories = [np.asarray(self._probe(dt, rho, gamma).energy) for rho in candidates]
        scores = params.convergence_score(histories, self.iterations)
        best = candidates[int(np.argmin(scores))]
        self.tuning = {"candidates": candidates, "scores": scores, "rho": best, "gamma": gamma,
                       "ms": 1e3 * (time.perf_counter() - t0)}
        return best, gamma
