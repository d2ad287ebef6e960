"""Statistics of one step, built from the device's status array (one small read per step)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass
class StepStats:
    """Statistics of one step. Energies in J, gradient norms in N, times in ms.

    ``iterations`` is the number of iterations actually used, ``objective`` the objective of the
    positions written to state_out; ``gradient_ratio`` = ‖∇ε‖/‖∇ε₀‖ there. ``converged``: the
    gradient norm reached the tolerance (the solver's ``tolerance``, or 1e-2 without one)
    relative to the larger of ‖∇ε₀‖ and the object's weight ‖(m_i g)‖. ``reason`` (one sentence)
    says why state_out holds the best iterate of the step instead of the last one: the objective
    became non-finite, the guard ran out of restarts, or non-finite values were replaced — then
    ``failed`` is set and a run stops —, or the iterations ran past the best iterate (diverging at
    the end, or ending above the best objective by more than the slack: a very stiff step that K
    iterations cannot converge) — then the step is only not ``converged``. ``energy`` /
    ``gradient_norm`` hold the values at each convergence check (every ``check_every`` iterations
    and the last) when the solver records histories."""

    method: str
    iterations: int
    objective: float
    gradient_ratio: float
    rho: float
    gamma: float
    restarts: int
    local_ms: float | None
    global_ms: float | None
    total_ms: float
    converged: bool = False
    failed: bool = False
    reason: str | None = None
    energy: list[float] = field(default_factory=list)
    gradient_norm: list[float] = field(default_factory=list)

    def to_dict(self, history: bool = False) -> dict:
        d = asdict(self)
        if not history:
            d.pop("energy")
            d.pop("gradient_norm")
        return d
