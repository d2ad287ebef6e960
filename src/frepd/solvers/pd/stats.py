"""Statistics of one step, built from the device's status array (one small read per step)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from frepd.precision import precision_of
from frepd.solvers.pd.plan import CONVERGED_RATIO, GUARD_BACK, SLACK, StepPlan


@dataclass
class StepStats:
    """Statistics of one step. Energies in J, gradient norms in N, times in ms.

    ``iterations`` is the number of iterations actually used, ``objective`` the objective of the
    positions written to state_out; ``gradient_ratio`` = ‖∇ε‖/‖∇ε₀‖ there. ``converged``: the
    gradient norm reached the tolerance (the solver's ``tolerance``, or 1e-2 without one)
    relative to the larger of ‖∇ε₀‖ and the object's weight ‖(m_i g)‖. ``reason`` (one sentence)
    says why a step is not ``converged``: state_out holds the best iterate of the step instead of
    the last one because the objective became non-finite, the guard ran out of restarts, or
    non-finite values were replaced — then ``failed`` is set and a run stops —, or because the
    iterations ran past the best iterate (diverging at the end, or ending above the best
    objective by more than the slack); or the step ended at its floor above the tolerance (the
    gradient did not fall by 10 % over its last 64 iterations, or half of them: the rounding floor of the
    precision, docs/design.md, "Convergence test"); or its iterations ran out above the
    tolerance. ``energy`` /
    ``gradient_norm`` hold the values at each convergence check (every ``check_every`` iterations
    and the last) when the solver records histories. ``contact``: the step's contact between
    surfaces (None without it): ``pairs`` closer than their gap plus margin, ``min_clearance`` (m,
    the smallest distance between two drawn surfaces of a listed pair; the query distance when
    none is listed), ``bound_hits`` (updates a displacement bound held), ``overflows`` (candidate
    lists that ran out of room), ``detections`` and ``refreshes`` (bounds set anew from the lists)."""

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
    contact: dict | None = None

    def to_dict(self, history: bool = False) -> dict:
        """The statistics as a JSON-ready dict; the per-check histories only with ``history``."""
        d = asdict(self)
        if not history:
            d.pop("energy")
            d.pop("gradient_norm")
        return d


def step_stats(sched: np.ndarray, layout, plan: StepPlan, method: str, weight: float, total_ms: float,
               timers: dict | None) -> StepStats:
    """The StepStats of a step of ``method`` from its ``sched`` array (read back; ``layout``: the
    solver's layout kernels module), its plan, the weight ‖(m_i g)‖ (N), its time (ms) and the
    local/global timers (s, None when not timed)."""
    g = layout
    iterations = int(sched[g.SCHED_ITERATION])
    fell_back = bool(sched[g.SCHED_FELL_BACK])
    energy = sched[g.SCHED_BEST_ENERGY] if fell_back else sched[g.SCHED_ENERGY]
    gradient = sched[g.SCHED_BEST_GRADIENT] if fell_back else sched[g.SCHED_GRADIENT]
    g0 = sched[g.SCHED_START_GRADIENT]
    ratio = float(gradient / g0) if g0 > 0 else 0.0
    scale = max(g0, weight)
    settled = gradient <= (plan.tolerance or CONVERGED_RATIO) * scale if scale > 0 else True
    reason, failed = None, False
    stalled = int(sched[g.SCHED_STALLED_CHECKS])
    if sched[g.SCHED_SANITIZED]:
        reason = "non-finite positions or velocities were replaced by the start of the step (zero velocity)"
        failed = True
    elif fell_back:
        # a broken iteration fails the step; one that only ran past its best iterate (a late
        # divergence, a last iterate above the best) ends on that best iterate, unconverged
        best = int(sched[g.SCHED_BEST_ITERATION])
        if sched[g.SCHED_GAVE_UP]:
            why, failed = f"the divergence guard gave up after {int(sched[g.SCHED_RESTARTS])} restarts", True
        elif sched[g.SCHED_FIRST_NONFINITE] >= 0 and not math.isfinite(sched[g.SCHED_ENERGY]):
            why = f"the objective became non-finite at iteration {int(sched[g.SCHED_FIRST_NONFINITE])}"
            failed = True
        elif sched[g.SCHED_RESTART_PENDING]:
            why = "the objective was diverging when the iterations ran out"
        else:
            why = f"the objective ended at {sched[g.SCHED_ENERGY]:.6g} J, above the best by more than {SLACK:g}"
        reason = f"{why}; kept the best iterate (iteration {best}, objective {energy:.6g} J)"
    elif not settled and stalled >= floor_checks(plan):
        reason = floor_reason(gradient / scale, stalled, plan, precision_of(layout.__name__))
    elif not settled:
        reason = (f"the {iterations} iterations ran out with the gradient at {gradient / scale:.3g} of its scale, "
                  f"above the tolerance {plan.tolerance or CONVERGED_RATIO:g}")
    return StepStats(
        method=method, iterations=iterations, objective=float(energy), gradient_ratio=ratio,
        rho=float(sched[g.SCHED_RHO]), gamma=float(sched[g.SCHED_GAMMA]),
        restarts=int(sched[g.SCHED_RESTARTS]),
        local_ms=None if timers is None else 1e3 * timers["local"],
        global_ms=None if timers is None else 1e3 * timers["global"],
        total_ms=total_ms, converged=reason is None and bool(settled),
        failed=failed, reason=reason,
    )


def floor_checks(plan: StepPlan) -> int:
    """Checks without progress after which a step sits at its floor: those of GUARD_BACK (64)
    iterations, or of half the step's iterations when it has fewer than 128."""
    return max(2, -(-min(GUARD_BACK, plan.iterations // 2) // plan.check_every))


def floor_reason(ratio: float, stalled: int, plan: StepPlan, precision: str) -> str:
    """The reason of a step that ended at its floor: the gradient ratio (of its scale) it stayed
    at over the last ``stalled`` checks."""
    return (f"ended at the rounding floor of {precision}: the gradient stayed at {ratio:.3g} of its scale, above "
            f"the tolerance {plan.tolerance or CONVERGED_RATIO:g}, over the last {stalled} checks "
            f"({stalled * plan.check_every} iterations) without falling by 10 % (or the iteration is too slow "
            "for this step)")
