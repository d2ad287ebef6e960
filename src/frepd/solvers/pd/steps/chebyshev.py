"""Chebyshev-accelerated relaxed Jacobi (Wang 2015)."""

from frepd.solvers.pd.steps.base import GlobalStep


class Chebyshev(GlobalStep):
    name = "chebyshev"
    relaxed = True
    chebyshev = True
    tuning = "spectrum"
