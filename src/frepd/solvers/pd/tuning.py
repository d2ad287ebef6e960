"""Automatic ρ and γ of a global step (DESIGN §5): γ from the spectrum of D⁻¹A, ρ refined by
short probe runs on a generic deformation. The solver caches the result."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from frepd.solvers import parameters as params

# probe(rho, gamma, method) -> (energy history, gradient-norm history) of one probe step
Probe = Callable[[float, float, str], tuple[np.ndarray, np.ndarray]]


@dataclass
class Tuning:
    """Chosen (ρ, γ) and how: the candidate ρ values and their scores (lower is better), ms."""

    rho: float
    gamma: float
    candidates: list[float] = field(default_factory=list)
    scores: list[float] = field(default_factory=list)
    ms: float = 0.0


def tune(kind: str, probe: Probe, spectrum: Callable[[], tuple[float, float]], rho, gamma,
         iterations: int) -> Tuning:
    """(ρ, γ) for a global step whose ``tuning`` kind is ``kind`` (see GlobalStep), scored for a
    solver that runs ``iterations`` iterations per step. ``rho`` / ``gamma`` are numbers to keep
    or "auto"; ``spectrum()`` gives (μmin, μmax) of D⁻¹A."""
    t0 = time.perf_counter()
    if kind == "none":
        return Tuning(0.0, 1.0)
    if kind == "direct":
        gamma = 1.0
        if rho != "auto":
            return Tuning(float(rho), gamma)
        g = probe(0.0, 1.0, "direct")[1]
        tail = g[-10:]
        ratio = (tail[-1] / tail[0]) ** (1.0 / (len(tail) - 1)) if tail[0] > 0 and tail[-1] > 0 else 0.9
        candidates = params.rho_candidates(float(np.clip(ratio, 0.0, 0.9999)), 5)
        method = "direct+chebyshev"
    else:
        mu_min, mu_max = spectrum()
        rho_lin, gamma_opt = params.linear_optimum(mu_min, mu_max)
        gamma = gamma_opt if gamma == "auto" else float(gamma)
        if kind == "jacobi":
            return Tuning(0.0, gamma)
        if rho != "auto":
            return Tuning(float(rho), gamma)
        candidates = params.rho_candidates(rho_lin)
        method = "chebyshev"
    # A sequence with ρ needs ~1/(1-ρ) iterations to pay off; tuned for a longer horizon than the
    # step has (measured: ρ = 0.99997 at K = 64 on a 1 GPa box), it turns a contact into a launch.
    cap = 1.0 - 1.0 / iterations
    candidates = sorted({min(r, cap) for r in candidates}, reverse=True)
    histories = [probe(r, gamma, method)[0] for r in candidates]
    scores = params.convergence_score(histories, iterations)
    best = candidates[int(np.argmin(scores))]
    return Tuning(best, gamma, candidates, scores, 1e3 * (time.perf_counter() - t0))
