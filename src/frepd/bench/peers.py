"""``frepd bench peers``: one stretched-and-twisted step (docs/design.md, "Convergence test") solved by frepd's solvers
with and without Anderson acceleration (``frepd:<method>+anderson``: ``PDSolver(anderson=m)``,
the same ρ/γ as the plain solver) and by NVIDIA Newton's VBD and XPBD solvers (the
``frepd[peers]`` extra installs ``newton``).

The mesh is normalised (longest side 1 m) and deformed exactly as in ``bench convergence``;
zero velocity, no gravity, no contact (Newton's particle self-contact and particle-particle
contact off), h = 1/30 s, density 1000 kg/m³, Young's modulus E and Poisson ratio ν (default
1e5 Pa, 0.3). Material mapping, from the Lamé parameters μ = E/(2(1+ν)), λ = Eν/((1+ν)(1−2ν)):

* frepd: a strain constraint of weight 2μV and a volume constraint of weight 3λV per tet
  (``Material(youngs_modulus=E, poisson_ratio=ν)``, the small-strain match of its materials);
* Newton VBD and XPBD: ``add_soft_mesh(k_mu=μ, k_lambda=λ, k_damp=0)``, their Neo-Hookean
  (VBD) and deviatoric + volume constraint (XPBD) energies.

The energies differ, so each solver is measured against its own converged result x*: the
same solver run for ``reference_factor`` × ``iterations`` iterations (frepd's Chebyshev
against frepd's direct solver's, the same fixed point of the same energy). The position error
after k iterations is ‖x_k − x*‖/‖x_0 − x*‖ (x_k: a fresh step of k iterations; every solver
here is deterministic). Iterations to a tolerance: the first of a log-spaced grid of k that
reaches it, refined by bisection between it and the previous grid point. Times per iteration
are medians of three steps of ``iterations`` iterations, wall-clock and (CPU device) process
CPU time, from the same states every time (so frepd's graph is replayed, as in a simulation
loop); the time to a tolerance is the median of three steps of exactly the iterations it took
(after two untimed steps of that count: the second captures the graph), not iterations × time
per iteration: with Anderson acceleration an iteration costs more where the safeguard replaces
iterates, which it does mostly once the objective has converged to rounding.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from frepd.bench import machine_description
from frepd.bench.convergence import normalize, stretch_and_twist
from frepd.bench.scale import run_context, timed
from frepd.errors import FrepdInputError
from frepd.physics.builder import ModelBuilder
from frepd.physics.materials import Material
from frepd.physics.surface_contact import ContactSettings

DT = 1.0 / 30.0
DENSITY = 1000.0
TOLERANCES = ("1e-2", "1e-3")
SOLVERS = ("frepd:direct", "frepd:chebyshev", "frepd:direct+anderson", "frepd:chebyshev+anderson", "newton:vbd",
           "newton:xpbd")
ANDERSON_WINDOW = 5  # Peng et al.'s m
# Newton's default soft_body_relaxation (0.9) diverges on this case; 0.5 is stable.
XPBD_RELAXATION = 0.5
GRID_POINTS = 12
TIMED_REPEATS = 3


def require_newton():
    """Import newton, or raise FrepdInputError with one sentence saying how to install it."""
    try:
        import newton
    except ImportError:
        raise FrepdInputError("bench peers needs NVIDIA Newton, which is not installed here: install frepd's "
                              "peers extra (or pip install newton) and run the command again") from None
    return newton


class FrepdRunner:
    """One step of a frepd global step with k iterations from the deformed start (Anderson
    acceleration with window ``anderson``, 0: off; ρ/γ tuned for the plain solver)."""

    def __init__(self, rest, tets, deformed, material: Material, method: str, iterations: int,
                 device: str, precision: str, anderson: int = 0):
        from frepd.solvers.pd import PDSolver

        builder = ModelBuilder(gravity=(0.0, 0.0, 0.0))
        builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
        builder.add_solid(rest, tets, material)
        self.model = builder.finalize(device=device, precision=precision)
        self.method, self.deformed, self.anderson = method, deformed, anderson
        t0 = time.perf_counter()
        tuner = PDSolver(self.model, method, iterations=iterations)
        self.rho, self.gamma = tuner.parameters(DT)
        self.setup_ms = 1e3 * (time.perf_counter() - t0)
        self._solvers: dict = {}
        # the same states for every run, as a simulation loop has: the solver's graph is replayed
        self._start, self._out = self.model.state(deformed), self.model.state()

    def safeguard_counts(self) -> dict[str, int] | None:
        """Accelerated iterates the last step accepted / replaced by the plain ones (None without AA)."""
        solver = next(iter(self._solvers.values()))
        return None if solver.anderson is None else solver.anderson.counts()

    def run(self, k: int) -> tuple[np.ndarray, float, float]:
        """Positions (N×3, m) after a step of k iterations, and the step's wall-clock and CPU ms."""
        from frepd.solvers.pd import PDSolver

        if k not in self._solvers:
            self._solvers = {k: PDSolver(self.model, self.method, iterations=k, rho=self.rho, gamma=self.gamma,
                                         anderson=self.anderson)}
        wall, cpu = timed(lambda: self._solvers[k].step(self._start, self._out, None, DT), self.model.device)
        return self._out.positions(), wall, cpu


class NewtonRunner:
    """One step of Newton's SolverVBD or SolverXPBD with k iterations from the deformed start."""

    def __init__(self, rest, tets, deformed, material: Material, method: str, device: str):
        import warp as wp

        newton = require_newton()
        mu, lam = material.lame
        builder = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        builder.add_soft_mesh(pos=wp.vec3(0.0, 0.0, 0.0), rot=wp.quat_identity(), scale=1.0,
                              vel=wp.vec3(0.0, 0.0, 0.0), vertices=[wp.vec3(*p) for p in rest],
                              indices=np.asarray(tets, dtype=np.int32).reshape(-1).tolist(), density=DENSITY,
                              k_mu=mu, k_lambda=lam, k_damp=0.0, add_surface_mesh_edges=False)
        if method == "vbd":
            builder.color()
        t0 = time.perf_counter()
        self.model = builder.finalize(device=device)
        # no particle-particle contact: its kernel is not what is compared
        self.model.particle_max_radius = 0.0
        self.model.particle_grid = None
        if method == "vbd":
            self.solver = newton.solvers.SolverVBD(self.model, iterations=1, particle_enable_self_contact=False)
        else:
            self.solver = newton.solvers.SolverXPBD(self.model, iterations=1, soft_body_relaxation=XPBD_RELAXATION)
        self.setup_ms = 1e3 * (time.perf_counter() - t0)
        self.deformed = np.asarray(deformed, dtype=np.float32)
        self.device = device
        self.control = self.model.control()

    def run(self, k: int) -> tuple[np.ndarray, float, float]:
        """Positions (N×3, m) after a step of k iterations from the deformed start, and the step's wall-clock
        and CPU ms."""
        a, b = self.model.state(), self.model.state()
        a.particle_q.assign(self.deformed)
        a.particle_qd.zero_()
        a.clear_forces()
        self.solver.iterations = k
        wall, cpu = timed(lambda: self.solver.step(a, b, self.control, None, DT), self.device)
        return b.particle_q.numpy().astype(np.float64), wall, cpu


def _error(x: np.ndarray, x_star: np.ndarray, x0: np.ndarray) -> float:
    return float(np.linalg.norm(x - x_star) / np.linalg.norm(x0 - x_star))


def convergence(runner, iterations: int, x_star: np.ndarray, x0: np.ndarray) -> dict:
    """Position errors on a log grid of k ≤ ``iterations`` and iterations to each tolerance."""
    grid = sorted({int(k) for k in np.geomspace(1, iterations, GRID_POINTS).round()})
    errors = {}

    def error(k: int) -> float:
        if k not in errors:
            x = runner.run(k)[0]
            errors[k] = _error(x, x_star, x0) if np.all(np.isfinite(x)) else float("inf")
        return errors[k]

    reached = {}
    for tol in TOLERANCES:
        target = float(tol)
        hit = next((k for k in grid if error(k) < target), None)
        if hit is not None:
            lo = max([k for k in grid if k < hit], default=0)
            while hit - lo > 1:
                mid = (lo + hit) // 2
                lo, hit = (lo, mid) if error(mid) < target else (mid, hit)
        reached[tol] = hit
    return {"iterations_to": reached, "errors": {str(k): errors[k] for k in sorted(errors)}}


def time_to(runner, k: int | None, cpu: bool, counts=None) -> tuple[float | None, float | None, dict | None]:
    """Wall-clock and (``cpu``) process CPU ms of a step of k iterations (median of TIMED_REPEATS
    after one untimed step), and ``counts()`` after it (the Anderson safeguard's); Nones for
    k = None."""
    if k is None:
        return None, None, None
    runner.run(k)
    runner.run(k)  # the first step runs eagerly, the second captures its graph (PDSolver's use_graph)
    wall, cpu_ms = np.median(np.array([runner.run(k)[1:] for _ in range(TIMED_REPEATS)]), axis=0)
    return float(wall), float(cpu_ms) if cpu else None, counts() if counts else None


def run_peers(mesh: str | Path, solvers=SOLVERS, iterations: int = 256, youngs_modulus: float = 1e5,
              poisson_ratio: float = 0.3, device: str = "cpu", precision: str = "float32",
              reference_factor: int = 4, progress=None, anderson: int = ANDERSON_WINDOW) -> dict:
    """The peers table: per solver ms per iteration, iterations and ms to position errors
    1e-2 / 1e-3 against its own converged result; ``anderson``: the window m of the
    ``+anderson`` solvers. Returns the JSON document."""
    import warp as wp

    from frepd.io.meshes import load_solid

    unknown = [s for s in solvers if s not in SOLVERS]
    if unknown:
        raise FrepdInputError(f"unknown solver '{unknown[0]}' in --solvers; choose from {', '.join(SOLVERS)}")
    if iterations < 2 or reference_factor < 2:
        raise FrepdInputError("--iterations must be at least 2 and --reference-factor at least 2")
    if anderson < 1:
        raise FrepdInputError(f"--anderson must be an integer >= 1 (the window m), got {anderson}")
    if any(s.startswith("newton:") for s in solvers):
        newton = require_newton()
    material = Material(youngs_modulus=youngs_modulus, poisson_ratio=poisson_ratio, density=DENSITY)
    vertices, tets = load_solid(mesh)
    rest = normalize(vertices)
    deformed = stretch_and_twist(rest)
    mu, lam = material.lame
    result = {"benchmark": "peers", "mesh": str(mesh), "vertices": int(len(rest)), "tets": int(len(tets)),
              "device": str(wp.get_device(device)), "precision": precision, "machine": machine_description(),
              **run_context(), "newton": newton.__version__ if any(s.startswith("newton:") for s in solvers)
              else None, "dt": DT, "youngs_modulus": youngs_modulus, "poisson_ratio": poisson_ratio,
              "lame_mu": mu, "lame_lambda": lam, "density": DENSITY, "iterations": iterations,
              "reference_iterations": reference_factor * iterations, "xpbd_relaxation": XPBD_RELAXATION,
              "anderson_window": anderson,
              "solvers": {}}
    references: dict = {}
    for name in solvers:
        family, method = name.split(":")
        if progress:
            progress(f"{name}: setup")
        if family == "frepd":
            method, accelerated = method.removesuffix("+anderson"), method.endswith("+anderson")
            runner = FrepdRunner(rest, tets, deformed, material, method, iterations, device, precision,
                                 anderson if accelerated else 0)
            reference_key = "frepd"
            if reference_key not in references:
                if progress:
                    progress("frepd: reference (direct, float64)")
                exact = FrepdRunner(rest, tets, deformed, material, "direct", 2, device, "float64")
                references[reference_key] = exact.run(reference_factor * iterations)[0]
        else:
            runner = NewtonRunner(rest, tets, deformed, material, method, device)
            reference_key = name
            if progress:
                progress(f"{name}: reference")
            references[reference_key] = runner.run(reference_factor * iterations)[0]
        x_star = references[reference_key]
        runner.run(iterations)  # compiles kernels (and factorises, for direct)
        runner.run(iterations)  # captures the solver's graph
        if progress:
            progress(f"{name}: timing")
        times = np.array([runner.run(iterations)[1:] for _ in range(TIMED_REPEATS)])
        safeguard = runner.safeguard_counts() if family == "frepd" else None
        ms_per_iteration, cpu_ms_per_iteration = np.median(times, axis=0) / iterations
        cpu_ms_per_iteration = None if wp.get_device(device).is_cuda else float(cpu_ms_per_iteration)
        if progress:
            progress(f"{name}: convergence")
        curve = convergence(runner, iterations, x_star, deformed)
        if progress:
            progress(f"{name}: time to each tolerance")
        counts = runner.safeguard_counts if family == "frepd" else None
        to = {t: time_to(runner, k, cpu_ms_per_iteration is not None, counts)
              for t, k in curve["iterations_to"].items()}
        entry = {"ms_per_iteration": float(ms_per_iteration), "cpu_ms_per_iteration": cpu_ms_per_iteration,
                 "setup_ms": runner.setup_ms, "reference": reference_key, **curve,
                 "ms_to": {t: v[0] for t, v in to.items()}, "cpu_ms_to": {t: v[1] for t, v in to.items()}}
        if family == "frepd":
            entry.update(rho=runner.rho, gamma=runner.gamma, anderson=runner.anderson, anderson_iterates=safeguard,
                         anderson_iterates_to={t: v[2] for t, v in to.items()})
        result["solvers"][name] = entry
    return result


def plot_peers(result: dict, path: str | Path) -> None:
    """Position error against iterations and against milliseconds (process CPU time on a CPU
    device), one line per solver."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    cpu = all(run["cpu_ms_per_iteration"] is not None for run in result["solvers"].values())
    for name, run in result["solvers"].items():
        k = np.array([int(i) for i in run["errors"]])
        e = np.maximum(np.array(list(run["errors"].values())), 1e-9)
        axes[0].loglog(k, e, "o-", ms=3, label=name)
        axes[1].loglog(k * run["cpu_ms_per_iteration" if cpu else "ms_per_iteration"], e, "o-", ms=3, label=name)
    for ax, xlabel in zip(axes, ("iterations", "process CPU time (ms)" if cpu else "time (ms)"), strict=True):
        ax.set_xlabel(xlabel)
        ax.set_ylabel("‖x_k − x*‖ / ‖x_0 − x*‖")
        ax.grid(True, which="both", alpha=0.3)
        ax.set_ylim(1e-5, 2)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{Path(result['mesh']).name}: {result['tets']} tets, E = {result['youngs_modulus']:g} Pa, "
                 f"ν = {result['poisson_ratio']}, {result['device']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
