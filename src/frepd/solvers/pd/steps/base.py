"""What a global step of the PD iteration is: how the combine kernel uses the Jacobi increment, and
an optional exact or approximate linear solve that replaces it."""

from __future__ import annotations

from typing import ClassVar

import warp as wp

from frepd.physics.model import Model


class GlobalStep:
    """A global step. The residual kernel computes, for the current iterate q, the right-hand
    side b and the Jacobi increment δ̂ = D⁻¹(b - A q) (the move to the Jacobi point); ``solve`` may
    overwrite δ̂ with the move δ to a better solution of A (q + δ) = b; the combine kernel then
    forms the next iterate from q and the move.

    Class attributes: ``name`` (the method name users pass), ``reduced`` (the residual kernel
    writes the right-hand side of the system with pinned vertices eliminated, for ``solve``),
    ``relaxed`` (the combine scales the step by γ), ``chebyshev`` (Chebyshev acceleration),
    ``capturable`` (all work is Warp launches, so the loop can run as one CUDA graph) and
    ``tuning`` ("none": ρ = 0, γ = 1; "jacobi": γ from the spectrum, ρ = 0; "spectrum": γ and the
    starting ρ from the spectrum, ρ refined by probe runs; "direct": ρ from a probe of the direct
    solver's gradient decay)."""

    name: ClassVar[str]
    reduced: ClassVar[bool] = False
    relaxed: ClassVar[bool] = False
    chebyshev: ClassVar[bool] = False
    capturable: ClassVar[bool] = True
    tuning: ClassVar[str] = "none"

    def __init__(self, cg_iterations: int = 10):
        self.cg_iterations = cg_iterations

    def prepare(self, model: Model, dt: float) -> None:
        """Set up what ``solve`` needs for steps of ``dt`` s on ``model`` (cached by the step
        until ``model.version`` or dt change)."""

    def solve(self, rhs: wp.array, increment: wp.array, contact_state: wp.array) -> None:
        """Overwrite the Jacobi increment with the step's move δ from the iterate: A_ff δ_f = rhs_f
        (rhs: the residual r on the free rows, the displacement to their targets on the rows of
        the pinned vertices and those held by contact, ``contact_state`` != 0). The Jacobi-type
        steps keep the increment as it is."""

    @property
    def setup_ms(self) -> float:
        """Time of the last (re)preparation, ms (0 when there is nothing to prepare)."""
        return 0.0
