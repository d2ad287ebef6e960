"""Relaxed Jacobi: q⁺ = q + γ D⁻¹ (b - A q)."""

from frepd.solvers.pd.steps.base import GlobalStep


class Jacobi(GlobalStep):
    name = "jacobi"
    relaxed = True
    tuning = "jacobi"
