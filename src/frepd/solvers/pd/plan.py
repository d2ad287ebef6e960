"""What one call of the step loop does (:class:`StepPlan`) and the device parameters it packs
for the convergence check and the divergence guard (docs/design.md, "Convergence test")."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from frepd.physics.model import Model
from frepd.solvers.pd.steps import GlobalStep

CONVERGED_RATIO = 1e-2  # relative gradient norm that counts as converged when no tolerance is set
MAX_RESTARTS = 32  # guard restarts of one step before it gives up
# "ended above its best" (and a rise the guard counts) must exceed this fraction of the objective
SLACK = 1e-2
# the guard's late-divergence test (convergence.rose_late) compares a rise with the checks of this
# many iterations before the sequence minimum; the rise must exceed LATE_RISE_FLOOR of the
# objective, or SLACK where colliders make the objective wander
GUARD_BACK = 64
LATE_RISE_FLOOR = 1e-3


@dataclass(frozen=True)
class StepPlan:
    """What one call of the iteration loop does: the global step, ρ and γ, the iteration count
    (fixed, or the limit with a tolerance), the checks, the guard, whether histories are kept,
    whether the loop runs as a captured graph, and the coarse correction before each global step."""

    step: GlobalStep
    rho: float
    gamma: float
    iterations: int
    check_every: int
    tolerance: float | None
    guard: bool
    history: bool
    graph: bool
    coarse: bool

    def checks(self) -> int:
        """Checks one step may make (the first iterate's included): the histories' length."""
        return -(-self.iterations // self.check_every) + 1


def pack_parameters(plan: StepPlan, model: Model, weight: float, guard_window: int, dt: float,
                    layout) -> np.ndarray:
    """The ``params`` array of a step (``layout``: the solver's layout kernels module):
    ``weight`` ‖(m_i g)‖ (N) scales the tolerance, ½ M h² |g|² (J, the objective of one step's
    fall) the slack; the guard's window and look-back in checks."""
    g, m = layout, model
    window = -(-guard_window // plan.check_every)
    back = -(-GUARD_BACK // plan.check_every)
    floor = SLACK if m.collider_count else LATE_RISE_FLOOR
    limit = plan.iterations if plan.tolerance is None else plan.checks() * plan.check_every - plan.check_every
    values = np.zeros(g.PARAM_SIZE)
    values[[g.PARAM_RHO, g.PARAM_GAMMA, g.PARAM_TOLERANCE, g.PARAM_MAX_ITERATIONS, g.PARAM_WINDOW,
            g.PARAM_GUARD, g.PARAM_MAX_RESTARTS, g.PARAM_SLACK, g.PARAM_FORCE_SCALE,
            g.PARAM_ENERGY_SCALE, g.PARAM_BACK, g.PARAM_RISE_FLOOR]] = [
        plan.rho, plan.gamma, plan.tolerance or 0.0, limit, window, float(plan.guard), MAX_RESTARTS,
        SLACK, weight, 0.5 * m.masses.sum() * dt * dt * float(np.dot(m.gravity, m.gravity)), back, floor]
    return values
