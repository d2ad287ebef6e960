"""``frepd bench convergence``: the standard convergence test of docs/design.md, "Convergence test".

The object is centred on its bounding box and scaled so its longest side is 1 m; its x
coordinates are multiplied by 1.3 and it is twisted about the y axis by an angle growing
linearly from 0 (lowest y) to 0.8 rad (highest y); zero velocity, no gravity, no contact,
h = 1/30 s, density 1000 kg/m³, strain constraints of weight s·V only, one step. The reference
ε* is the float64 direct solver run to convergence."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import warp as wp

from frepd.bench import machine_description
from frepd.io.meshes import SURFACE_SUFFIXES, load_solid
from frepd.physics.builder import ModelBuilder
from frepd.physics.materials import Material
from frepd.physics.surface_contact import ContactSettings
from frepd.precision import init_warp
from frepd.solvers.pd import PDSolver

TOLERANCES = ("1e-2", "1e-3", "1e-4")
DT = 1.0 / 30.0
SWEEP_EXPONENTS = np.arange(0.0, 3.75, 0.25)
TIMED_REPEATS = 3
# steps of the two alternating states before the drop's timed ones: each pair runs eagerly once,
# then captures its graph (PDSolver's use_graph)
CAPTURED = 4


def normalize(vertices: np.ndarray) -> np.ndarray:
    """Centre of the bounding box at the origin, longest side 1 m."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    return (vertices - 0.5 * (lo + hi)) / (hi - lo).max()


def stretch_and_twist(rest: np.ndarray, stretch: float = 1.3, twist: float = 0.8) -> np.ndarray:
    """x multiplied by ``stretch``, then rotated about y by 0 … ``twist`` rad from lowest to highest y."""
    q = rest.copy()
    q[:, 0] *= stretch
    y = q[:, 1]
    angle = twist * (y - y.min()) / (y.max() - y.min())
    c, s = np.cos(angle), np.sin(angle)
    x, z = q[:, 0].copy(), q[:, 2].copy()
    q[:, 0] = c * x + s * z
    q[:, 2] = -s * x + c * z
    return q


def build_model(rest: np.ndarray, tets: np.ndarray, stiffness: float, device: str, precision: str):
    """The Model of one solid of tetrahedra ``tets`` over ``rest`` (N×3, m) with PD ``stiffness`` (Pa), density
    1000 kg/m³ and no gravity, on ``device`` in ``precision`` ("float32" or "float64")."""
    builder = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest, tets, Material(stiffness=stiffness, density=1000.0))
    return builder.finalize(device=device, precision=precision)


def reference_energy(rest, tets, deformed, stiffness: float, device: str,
                     iterations: int = 3000) -> tuple[float, float]:
    """ε* of the implicit-Euler step (float64 direct solver, ``iterations`` local/global
    iterations) and the relative change of ε over its last 100 iterations (convergence check)."""
    model = build_model(rest, tets, stiffness, device, "float64")
    stats = PDSolver(model, "direct", iterations=iterations, check_every=1, history=True).step(
        model.state(deformed), model.state(), None, DT)
    energy = np.asarray(stats.energy)
    e_star = float(energy.min())
    return e_star, float((energy[-101] - energy[-1]) / (energy[0] - e_star))


def iterations_to(energy: np.ndarray, e_star: float) -> dict[str, int | None]:
    """Per tolerance of TOLERANCES, the first iteration whose relative energy gap (ε - ε*) / (ε₀ - ε*) is below
    it, or None if none is; ``energy`` (J) per iteration, ``e_star`` (J) the converged energy ε*."""
    gap = (energy - e_star) / (energy[0] - e_star)
    out = {}
    for tol in TOLERANCES:
        hit = np.flatnonzero(gap < float(tol))
        out[tol] = int(hit[0]) if hit.size else None
    return out


def measure(model, name: str, deformed, e_star: float, iterations: int, **options) -> dict:
    """One solver on the standard case: a warm-up step (compilation, tuning, factorisation) and one
    that captures the graph, then TIMED_REPEATS measured steps (deterministic, so each repeats the warm-up exactly);
    the time per iteration is their median."""
    solver = PDSolver(model, name.split("[")[0], iterations=iterations, check_every=1, history=True, **options)
    start, out = model.state(deformed), model.state()  # the same states every step: the graph is replayed
    t0 = time.perf_counter()
    solver.step(start, out, None, DT)
    setup_ms = 1e3 * (time.perf_counter() - t0)
    solver.step(start, out, None, DT)  # captures the graph
    runs = [solver.step(start, out, None, DT) for _ in range(TIMED_REPEATS)]
    stats = runs[0]
    energy = np.asarray(stats.energy)
    ms_per_iteration = float(np.median([r.total_ms for r in runs])) / iterations
    its = iterations_to(energy, e_star)
    grad = np.asarray(stats.gradient_norm)
    return {
        "iterations_to": its,
        "ms_to": {k: (None if v is None else v * ms_per_iteration) for k, v in its.items()},
        "ms_per_iteration": ms_per_iteration,
        "us_per_tet_iteration": 1e3 * ms_per_iteration / len(model.tets),
        "local_ms_per_iteration": None if stats.local_ms is None else stats.local_ms / iterations,
        "global_ms_per_iteration": None if stats.global_ms is None else stats.global_ms / iterations,
        "first_step_ms": setup_ms,
        "final_energy_gap": float((energy[-1] - e_star) / (energy[0] - e_star)),
        "final_gradient_ratio": float(grad[-1] / grad[0]),
        "rho": stats.rho if "chebyshev" in name else None,
        "gamma": stats.gamma,
        "restarts": stats.restarts,
        "energy": energy.tolist(),
    }


DROP_STEPS = 45
DROP_DT = 1.0 / 60.0


def dropped_object(rest: np.ndarray, tets: np.ndarray, stiffness: float, device: str, precision: str,
                   iterations: int, tolerance: float | None, method: str = "chebyshev") -> dict:
    """The object (longest side 1 m, density 1000 kg/m³, Young's modulus ``stiffness`` Pa, ν = 0.3)
    dropped from 0.25 m onto the ground (μ = 0.5) for DROP_STEPS steps of DROP_DT s, K =
    ``iterations`` per step or a ``tolerance`` with that limit: iterations and ms per step."""
    builder = ModelBuilder()
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest - [0.0, rest[:, 1].min() - 0.25, 0.0], tets,
                      Material(youngs_modulus=stiffness, poisson_ratio=0.3, density=1000.0))
    builder.add_ground(0.0, friction=0.5)
    model = builder.finalize(device=device, precision=precision)
    solver = PDSolver(model, method, iterations=iterations, tolerance=tolerance)
    solver.parameters(DROP_DT)  # tuning outside the measured steps
    a, b = model.state(), model.state()
    used, ms, failed = [], [], 0
    for _ in range(DROP_STEPS):
        stats = solver.step(a, b, None, DROP_DT)
        used.append(stats.iterations)
        ms.append(stats.total_ms)
        failed += stats.failed
        a, b = b, a
    return {"tolerance": tolerance, "method": method, "iterations_limit": iterations,
            "mean_iterations": float(np.mean(used)), "max_iterations": int(max(used)),
            "last_10_mean_iterations": float(np.mean(used[-10:])), "mean_ms_per_step": float(np.mean(ms[CAPTURED:])),
            "failed_steps": int(failed), "final_min_height": float(a.positions()[:, 1].min()),
            "iterations_per_step": used}


def run_convergence(mesh: str | Path, stiffnesses=(1e4, 1e5, 1e6),
                    solvers=("jacobi", "chebyshev", "direct", "direct+chebyshev", "cg"),
                    iterations: int = 400, device: str = "cpu", precision: str = "float32",
                    sweep: bool = False, quality: bool = False, mesher: str = "tetgen",
                    progress=None, tolerance: float | None = None) -> dict:
    """Run the standard case for each stiffness (Pa) and solver; returns the JSON document.

    ``sweep`` adds Chebyshev runs with hand-picked ρ = 1 - 2^j (1 - ρ_lin), without the
    divergence guard, as ``chebyshev[rho=...]`` entries and a ``best_hand_picked`` summary.
    ``tolerance`` adds, per stiffness, a dropped-object run with fixed K = ``iterations`` and
    one stopping at that tolerance (``dropped``: iterations and ms per step of each)."""
    init_warp()
    vertices, tets = load_solid(mesh, quality=quality, mesher=mesher)
    rest = normalize(vertices)
    deformed = stretch_and_twist(rest)
    result = {
        "mesh": str(mesh), "vertices": int(len(rest)), "tets": int(len(tets)),
        "device": str(wp.get_device(device)), "precision": precision, "dt": DT,
        "iterations": iterations, "mesher": mesher if Path(mesh).suffix.lower() in SURFACE_SUFFIXES else None,
        "machine": machine_description(),
        "cases": [],
    }
    for stiffness in stiffnesses:
        e_star, tail_change = reference_energy(rest, tets, deformed, stiffness, device)
        model = build_model(rest, tets, stiffness, device, precision)
        tuner = PDSolver(model, "chebyshev", iterations=iterations)
        t0 = time.perf_counter()
        rho, gamma = tuner.parameters(DT)
        case = {"stiffness": stiffness, "rho": rho, "gamma": gamma, "spectrum": list(tuner.spectrum(DT)),
                "tuning_ms": 1e3 * (time.perf_counter() - t0), "reference_energy": e_star,
                "reference_last100_change": tail_change, "solvers": {}}
        runs = [(name, {}) for name in solvers]
        if sweep:
            mu_min, mu_max = case["spectrum"]
            rho_lin = (mu_max - mu_min) / (mu_max + mu_min)
            runs += [(f"chebyshev[rho={1 - 2**j * (1 - rho_lin):.6g}]",
                      {"rho": 1 - 2**j * (1 - rho_lin), "guard": False}) for j in SWEEP_EXPONENTS]
        for name, options in runs:
            if progress:
                progress(f"s={stiffness:g} {name}")
            case["solvers"][name] = measure(model, name, deformed, e_star, iterations, **options)
        if sweep:
            picked = {k: v for k, v in case["solvers"].items() if k.startswith("chebyshev[")}
            case["best_hand_picked"] = {
                tol: min((v["iterations_to"][tol] for v in picked.values() if v["iterations_to"][tol] is not None),
                         default=None) for tol in TOLERANCES}
        if tolerance is not None:
            if progress:
                progress(f"s={stiffness:g} dropped object")
            case["dropped"] = [dropped_object(rest, tets, stiffness, device, precision, iterations, tol)
                               for tol in (None, tolerance)]
        result["cases"].append(case)
    return result


def plot_convergence(result: dict, path: str | Path) -> None:
    """Relative energy gap against iterations and against milliseconds, one row per stiffness."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = result["cases"]
    fig, axes = plt.subplots(len(cases), 2, figsize=(11, 3.6 * len(cases)), squeeze=False)
    for row, case in zip(axes, cases, strict=True):
        e_star = case["reference_energy"]
        for name, run in case["solvers"].items():
            if name.startswith("chebyshev["):
                continue
            e = np.asarray(run["energy"])
            gap = np.maximum((e - e_star) / (e[0] - e_star), 1e-12)
            k = np.arange(len(e))
            row[0].semilogy(k, gap, label=name)
            row[1].semilogy(k * run["ms_per_iteration"], gap, label=name)
        for ax, xlabel in zip(row, ("iteration", "time (ms)"), strict=True):
            ax.set_xlabel(xlabel)
            ax.set_ylabel("relative energy gap")
            ax.set_title(f"s = {case['stiffness']:g} Pa")
            ax.grid(True, which="both", alpha=0.3)
            ax.set_ylim(1e-6, 2)
        row[0].legend(fontsize=8)
    fig.suptitle(f"{Path(result['mesh']).name}: {result['tets']} tets, {result['device']}, {result['precision']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
