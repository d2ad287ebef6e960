"""Automatic ρ and γ of a global step (docs/design.md, "Convergence test"): γ from the spectrum of D⁻¹A, ρ from the
spectrum too, refined by short probe runs on a generic deformation where they pay.

Budget: a probe run costs :func:`probe_cost` constraint-iterations (constraints plus the
launches of one iteration, PROBE_ITERATION_OVERHEAD, per probe iteration). The candidates ρ_j
are first capped by the step's iteration budget (:func:`horizon_cap`) and merged; one candidate
left needs no probe. Otherwise all of them are probed when their runs together fit in PROBE_WORK
constraint-iterations (about a second of CPU time); larger models take the purely spectral rule
of :func:`spectral_rho` (1 − ρ = SPECTRAL_SCALE · (1 − ρ_lin)^SPECTRAL_POWER, at least
√2 (1 − ρ_lin), capped), a fit of the best hand-picked ρ for a 1e-3 energy gap on stiff and soft
solids (docs/design.md, "Global step"). The solver caches the result (in memory, and on disk:
solvers/pd/tuning_cache.py), keyed by :func:`tuning_inputs`."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from frepd.solvers import parameters as params

if TYPE_CHECKING:
    from frepd.solvers.pd.options import SolverOptions

# probe(rho, gamma, method) -> (energy history, gradient-norm history) of one probe step
Probe = Callable[[float, float, str], tuple[np.ndarray, np.ndarray]]
PROBE_WORK = 4e6  # constraint-iterations all probe runs of one tuning may take
# the launches of one probe iteration (local step, residual, combine, check with its reductions)
# cost about as much as this many constraints on the CPU
PROBE_ITERATION_OVERHEAD = 2000
HORIZON = 10.0  # (1 − ρ) · iterations² of a Chebyshev sequence that pays off (see horizon_cap)
# a fit 1 − ρ = 0.15 (1 − ρ_lin)^0.62 of the best ρ for a 1e-3 energy gap in 400 iterations of the
# standard convergence test; the scale is √2 × 0.15: stiff boxes want more damping, and the
# iteration count rises more slowly on that side of the optimum (docs/design.md, "Global step")
SPECTRAL_SCALE, SPECTRAL_POWER = 0.21, 0.62
# the direct step's ρ is its probe's gradient decay rate (decay_rate) over DECAY_SPAN iterations
# before the gradient norm falls below DECAY_FLOOR of its start or DECAY_NOISE × its lowest
DECAY_SPAN, DECAY_FLOOR, DECAY_NOISE = 10, 1e-4, 10.0


@dataclass
class Tuning:
    """Chosen (ρ, γ) and how: ``rule`` ("given", "fixed" for steps without ρ, "single
    candidate", "probes", "spectral"), the spectrum (μmin, μmax) when one was needed, the
    candidate ρ values and their probe scores (lower is better), the time it took (ms) and
    whether it came from the disk cache (``ms`` is then the time to read it)."""

    rho: float
    gamma: float
    candidates: list[float] = field(default_factory=list)
    scores: list[float] = field(default_factory=list)
    ms: float = 0.0
    rule: str = "given"
    spectrum: list[float] | None = None
    cached: bool = False

    def to_dict(self) -> dict:
        """The tuning as a JSON-ready dict (what the disk cache stores)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> Tuning:
        """The Tuning of :meth:`to_dict`'s output; raises TypeError / ValueError on anything else."""
        tuning = cls(**data)
        numbers = [tuning.rho, tuning.gamma, tuning.ms, *tuning.candidates, *tuning.scores, *(tuning.spectrum or [])]
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in numbers):
            raise ValueError("a tuning holds numbers")
        if not isinstance(tuning.rule, str) or not np.isfinite([tuning.rho, tuning.gamma]).all():
            raise ValueError("a tuning has a rule and finite ρ, γ")
        return tuning


def horizon_cap(iterations: int, contact: bool) -> float:
    """Largest ρ for a step of ``iterations`` iterations. A Chebyshev sequence with ρ reaches a
    1e-3 energy gap in n ≈ √(HORIZON / (1 − ρ)) iterations, so a longer horizon than the step has
    only wastes it: ρ ≤ 1 − HORIZON / K². With colliders (``contact``) the cap is 1 − 1/K: a
    sequence tuned for a longer horizon than the step turns a stiff object's contact into a
    launch (docs/design.md, "Global step")."""
    return 1.0 - 1.0 / iterations if contact else max(1.0 - HORIZON / iterations**2, 0.0)


def probe_cost(constraints: int, iterations: int) -> float:
    """Constraint-iterations one probe run of ``iterations`` iterations costs on a model with
    ``constraints`` constraints (the unit of PROBE_WORK)."""
    return float(constraints + PROBE_ITERATION_OVERHEAD) * iterations


def decay_rate(gradient: np.ndarray, span: int = DECAY_SPAN) -> float:
    """Gradient-norm decay per iteration of a probe run: over the ``span`` iterations before the
    norm first falls below DECAY_FLOOR of its start or, once it has fallen 1/DECAY_NOISE of the
    way, below DECAY_NOISE × its lowest value (past that the run sits at its rounding floor, whose
    tail ratio near 1 would make the direct step's ρ nearly 1); a run that never gets there gives
    its last span's rate. 0 for a gradient that vanishes, 0.9 without a usable history."""
    g = np.asarray(gradient, dtype=np.float64)
    if g.size < 2 or not np.isfinite(g).all() or g[0] <= 0:
        return 0.9
    relative = g / g[0]
    floor = DECAY_NOISE * relative.min()
    cutoff = max(DECAY_FLOOR, floor) if floor < 1.0 else DECAY_FLOOR
    below = np.flatnonzero(relative[1:] < cutoff) + 1
    end = int(below[0]) if below.size else len(g) - 1
    if g[end] <= 0:
        return 0.0
    start = max(end - span, 0)
    return float((g[end] / g[start]) ** (1.0 / (end - start)))


def spectral_rho(rho_lin: float) -> float:
    """ρ of the purely spectral rule (module docstring) for the linear optimum ρ_lin: the fit, at
    most 1 − √2 (1 − ρ_lin), the second candidate (the nonlinear iteration needs more damping
    than the linear one)."""
    gap = max(1.0 - rho_lin, 0.0)
    return min(1.0 - SPECTRAL_SCALE * gap**SPECTRAL_POWER, 1.0 - math.sqrt(2.0) * gap)


def tuning_inputs(options: SolverOptions, dt: float, shells: bool) -> dict:
    """The settings a tuning of a solver with ``options`` reads, for steps of ``dt`` s on a model
    with (``shells``) or without shells: the key, with the model, of the solver's in-memory and
    on-disk caches of tuned (ρ, γ). JSON values; a setting :func:`tune` does not read for this
    kind is left out, so changing it keeps the cached tuning."""
    kind = options.tuning_kind
    inputs = {"dt": dt, "kind": kind}
    if kind == "none":
        return inputs
    if kind != "direct":  # the direct steps take γ = 1
        inputs["gamma"] = options.gamma
    if kind == "jacobi":  # ρ = 0
        return inputs
    inputs["rho"] = options.rho
    if options.rho == "auto":  # probe runs
        inputs.update(budget=options.iteration_limit, delay=options.delay, probe_iterations=options.probe_iterations)
        if kind == "spectrum":  # its probes are Chebyshev steps; the direct ones take no coarse correction
            inputs["coarse"] = options.coarse and not shells
    return inputs


def tune(kind: str, probe: Probe, spectrum: Callable[[], tuple[float, float]], rho, gamma,
         iterations: int, probe_work: float, contact: bool) -> Tuning:
    """(ρ, γ) for a global step whose ``tuning`` kind is ``kind`` (see GlobalStep), scored for a
    solver that runs ``iterations`` iterations per step. ``rho`` / ``gamma`` are numbers to keep
    or "auto"; ``spectrum()`` gives (μmin, μmax) of D⁻¹A; ``probe_work`` is the cost of one
    probe run in constraint-iterations (see the module docstring for the budget); ``contact``:
    the model has colliders (see :func:`horizon_cap`)."""
    t0 = time.perf_counter()
    if kind == "none":
        return Tuning(0.0, 1.0, rule="fixed")
    cap = horizon_cap(iterations, contact)
    bounds = None
    if kind == "direct":
        gamma = 1.0
        if rho != "auto":
            return Tuning(float(rho), gamma)
        ratio = decay_rate(probe(0.0, 1.0, "direct")[1])
        candidates = params.rho_candidates(float(np.clip(ratio, 0.0, 0.9999)), 5)
        fallback = candidates[0]  # the direct solver's own gradient decay rate
        method = "direct+chebyshev"
    else:
        bounds = [float(x) for x in spectrum()]
        rho_lin, gamma_opt = params.linear_optimum(*bounds)
        gamma = gamma_opt if gamma == "auto" else float(gamma)
        if kind == "jacobi":
            return Tuning(0.0, gamma, rule="fixed", spectrum=bounds, ms=1e3 * (time.perf_counter() - t0))
        if rho != "auto":
            return Tuning(float(rho), gamma, spectrum=bounds, ms=1e3 * (time.perf_counter() - t0))
        candidates = params.rho_candidates(rho_lin)
        fallback = spectral_rho(rho_lin)
        method = "chebyshev"
    candidates = sorted({min(r, cap) for r in candidates}, reverse=True)
    if len(candidates) == 1 or len(candidates) * probe_work > PROBE_WORK:
        rule = "single candidate" if len(candidates) == 1 else "spectral"
        chosen = candidates[0] if len(candidates) == 1 else min(fallback, cap)
        return Tuning(chosen, gamma, candidates, [], 1e3 * (time.perf_counter() - t0), rule, bounds)
    histories = [probe(r, gamma, method)[0] for r in candidates]
    scores = params.convergence_score(histories, iterations)
    best = candidates[int(np.argmin(scores))]
    return Tuning(best, gamma, candidates, scores, 1e3 * (time.perf_counter() - t0), "probes", bounds)
