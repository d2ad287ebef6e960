"""Automatic Jacobi / Chebyshev parameters from the constant matrix.

For the splitting ``D⁻¹A`` with eigenvalues in ``[μmin, μmax]``, relaxed Jacobi with
``γ* = 2/(μmin+μmax)`` has iteration matrix ``I - γ* D⁻¹A`` of spectral radius
``ρ = (μmax-μmin)/(μmax+μmin)``: the linear optimum. The PD iteration is nonlinear, so the
solver refines ρ by a short pre-simulation (Wang 2015 §5.1) on a probe deformation."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

# Lanczos stops once the residual bound of both extreme Ritz values is this fraction of them
LANCZOS_TOLERANCE = 1e-4
LANCZOS_CHECK_EVERY = 10  # Lanczos steps between convergence checks of the tridiagonal matrix
DENSE_SIZE = 400  # free vertices up to which a dense eigensolver on the host is the faster way


def jacobi_spectrum(A: sp.spmatrix, device: str = "cpu", tolerance: float = LANCZOS_TOLERANCE,
                    max_steps: int | None = None) -> tuple[float, float]:
    """Smallest and largest eigenvalue (μmin, μmax, dimensionless) of D⁻¹A for a symmetric
    positive definite A (float64, host; D its diagonal): the eigenvalues of the similar matrix
    B = D^-½ A D^-½.

    Up to DENSE_SIZE rows a dense solve on the host; beyond, Lanczos on the Warp ``device``
    (float64 ``bsr_mv`` products, no reorthogonalisation: lost orthogonality only repeats Ritz
    values, the extreme ones still converge), stopped every LANCZOS_CHECK_EVERY steps once
    both extreme Ritz values θ have a residual bound β|s_last| ≤ ``tolerance`` · θ (each is
    then within that of an eigenvalue, in practice far closer), or after ``max_steps`` (default
    min(n, 3000)); the Ritz values always lie inside [μmin, μmax]. With no rows (every vertex
    pinned) there is nothing to iterate: (1, 1), so that γ = 1 and ρ = 0."""
    import warp as wp
    import warp.sparse as wsp
    import warp.utils as wutils

    from frepd.precision import kernel_module

    n = A.shape[0]
    if n == 0:
        return 1.0, 1.0
    scale = 1.0 / np.sqrt(A.diagonal())
    C = sp.coo_matrix(A)
    values = C.data * scale[C.row] * scale[C.col]
    if n <= DENSE_SIZE:
        w = np.linalg.eigvalsh(sp.coo_matrix((values, (C.row, C.col)), shape=A.shape).toarray())
        return float(w[0]), float(w[-1])
    k = kernel_module("solvers.pd.kernels.spectrum", "float64")
    B = wsp.bsr_from_triplets(n, n, wp.array(C.row.astype(np.int32), device=device),
                              wp.array(C.col.astype(np.int32), device=device),
                              wp.array(values, dtype=wp.float64, device=device))
    start = np.random.default_rng(0).standard_normal(n)
    v = wp.array(start / np.linalg.norm(start), dtype=wp.float64, device=device)
    w = wp.zeros_like(v)
    alphas, betas = [], []
    beta = 0.0
    steps = min(n, 3000) if max_steps is None else max_steps
    for j in range(1, steps + 1):
        wsp.bsr_mv(B, v, w, alpha=1.0, beta=-beta)  # w ← B v_j − β_j v_(j-1) (w held v_(j-1))
        alpha = wutils.array_inner(w, v)
        wp.launch(k.subtract_scaled, n, inputs=[w, v, alpha], device=device)
        beta = float(np.sqrt(wutils.array_inner(w, w)))
        alphas.append(alpha)
        betas.append(beta)
        if j % LANCZOS_CHECK_EVERY == 0 or j == steps or beta == 0.0:
            (low, low_residual), (high, high_residual) = _extreme_ritz_values(alphas, betas)
            if max(low_residual / low, high_residual / high) <= tolerance or beta == 0.0:
                break
        wp.launch(k.scale, n, inputs=[w, 1.0 / beta], device=device)
        v, w = w, v
    return low, high


def _extreme_ritz_values(alphas: list[float], betas: list[float]) -> tuple[tuple[float, float], ...]:
    """((θmin, residual bound), (θmax, residual bound)) of the Lanczos tridiagonal matrix with
    diagonal ``alphas`` and off-diagonal ``betas[:-1]``; the bound is β_last · |last component|
    of the Ritz vector."""
    from scipy.linalg import eigh_tridiagonal

    d, e, m = np.asarray(alphas), np.asarray(betas[:-1]), len(alphas)
    result = []
    for index in (0, m - 1):
        theta, s = eigh_tridiagonal(d, e, select="i", select_range=(index, index))
        result.append((float(theta[0]), abs(betas[-1] * s[-1, 0])))
    return tuple(result)


def linear_optimum(mu_min: float, mu_max: float) -> tuple[float, float]:
    """(ρ, γ*) of relaxed Jacobi for eigenvalues of D⁻¹A in [μmin, μmax]."""
    return (mu_max - mu_min) / (mu_max + mu_min), 2.0 / (mu_min + mu_max)


def rho_candidates(rho: float, count: int = 8, step: float = 0.5) -> list[float]:
    """ρ_j = 1 - 2^(j·step) (1 - ρ), j < count: the linear optimum and smaller values, which damp
    the nonlinearity of stiff materials better (docs/design.md, "Convergence test")."""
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
