"""Relaxed Jacobi: q⁺ = q + γ D⁻¹ (b - A q)."""

from frepd.solvers.pd.steps.base import GlobalStep


class Jacobi(GlobalStep):
    """Relaxed Jacobi: q⁺ = q + γ D⁻¹ (b - A q), γ from the spectrum, ρ = 0."""

    name = "jacobi"
    relaxed = True
    tuning = "jacobi"
