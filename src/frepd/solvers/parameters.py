"""Automatic Jacobi / Chebyshev parameters from the constant matrix.

For the splitting ``D⁻¹A`` with eigenvalues in ``[μmin, μmax]``, relaxed Jacobi with
``γ* = 2/(μmin+μmax)`` has iteration matrix ``I - γ* D⁻¹A`` of spectral radius
``ρ = (μmax-μmin)/(μmax+μmin)``: the linear optimum. The PD iteration is nonlinear, so the
solver refines ρ by a short pre-simulation (Wang 2015 §5.1) on a probe deformation."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla


def jacobi_spectrum(A: sp.spmatrix) -> tuple[float, float]:
    """Smallest and largest eigenvalue of D⁻¹A for symmetric positive definite A (Lanczos on
    the similar matrix D^-½ A D^-½; the smallest by shift-invert)."""
    n = A.shape[0]
    d = A.diagonal()
    scale = sp.diags(1.0 / np.sqrt(d))
    B = (scale @ A @ scale).tocsc()
    if n <= 400:
        w = np.linalg.eigvalsh(B.toarray())
        return float(w[0]), float(w[-1])
    v0 = np.random.default_rng(0).standard_normal(n)
    mu_max = spla.eigsh(B, k=1, which="LA", tol=1e-6, v0=v0, return_eigenvectors=False)[0]
    mu_min = spla.eigsh(B, k=1, sigma=0.0, which="LM", tol=1e-6, v0=v0, return_eigenvectors=False)[0]
    return float(mu_min), float(mu_max)


def linear_optimum(mu_min: float, mu_max: float) -> tuple[float, float]:
    """(ρ, γ*) of relaxed Jacobi for eigenvalues of D⁻¹A in [μmin, μmax]."""
    return (mu_max - mu_min) / (mu_max + mu_min), 2.0 / (mu_min + mu_max)


def rho_candidates(rho: float, count: int = 8, step: float = 0.5) -> list[float]:
    """ρ_j = 1 - 2^(j·step) (1 - ρ), j < count: the linear optimum and smaller values, which damp
    the nonlinearity of stiff materials better (DESIGN §5)."""
    return [max(1.0 - 2.0 ** (j * step) * (1.0 - rho), 0.0) for j in range(count)]


def convergence_score(histories: list[np.ndarray], iterations: int, tolerances=(1e-2, 1e-3)) -> list[float]:
    """Score of each energy history of a pre-simulation (lower is better) for a solver that runs
    ``iterations`` iterations. ε* is estimated as the lowest energy any history reached.

    If some history reaches the last tolerance within ``iterations``, the score is the number of
    iterations each needs to bring the relative energy gap below each tolerance, summed (a
    tolerance not reached counts 1.5 × the history length). Otherwise it is the gap left after
    ``iterations``: for short iteration budgets the best ρ is the one that gets furthest."""
    finite = [h[np.isfinite(h)] for h in histories]
    e_star = min((f.min() for f in finite if f.size), default=0.0)
    gaps = [(h - e_star) / max(h[0] - e_star, 1e-300) for h in histories]
    gaps = [np.where(np.isfinite(g), g, np.inf) for g in gaps]
    k = min(iterations, len(gaps[0]) - 1)
    if not any(np.any(g[: k + 1] < tolerances[-1]) for g in gaps):
        return [float(g[k]) for g in gaps]
    scores = []
    for g in gaps:
        score = 0.0
        for tol in tolerances:
            hit = np.flatnonzero(g < tol)
            score += hit[0] if hit.size else 1.5 * len(g)
        scores.append(float(score))
    return scores


def probe_positions(rest: np.ndarray) -> np.ndarray:
    """A large, generic deformation of the rest shape for pre-simulation: 20 % stretch along the
    longest bounding-box axis, 10 % squeeze across it, and a 0.6 rad twist about it."""
    lo, hi = rest.min(axis=0), rest.max(axis=0)
    axis = int(np.argmax(hi - lo))
    center = 0.5 * (lo + hi)
    p = rest - center
    t = (p[:, axis] - (lo[axis] - center[axis])) / max(hi[axis] - lo[axis], 1e-300)
    scale = np.full(3, 0.9)
    scale[axis] = 1.2
    p = p * scale
    a, b = [k for k in range(3) if k != axis]
    angle = 0.6 * t
    c, s = np.cos(angle), np.sin(angle)
    pa, pb = p[:, a].copy(), p[:, b].copy()
    p[:, a], p[:, b] = c * pa - s * pb, s * pa + c * pb
    return p + center
