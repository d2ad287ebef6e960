"""Chebyshev-accelerated relaxed Jacobi (Wang 2015)."""

from frepd.solvers.pd.steps.base import GlobalStep


class Chebyshev(GlobalStep):
    """Relaxed Jacobi with Chebyshev acceleration; γ and ρ tuned from the spectrum."""

    name = "chebyshev"
    relaxed = True
    chebyshev = True
    tuning = "spectrum"
