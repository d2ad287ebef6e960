"""The solver's settings: one validated, frozen :class:`SolverOptions`, and the checks it uses
(one FrepdInputError sentence for each bad value)."""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass

from frepd.errors import FrepdInputError
from frepd.solvers.pd.steps import GLOBAL_STEPS, GlobalStep

METHODS = tuple(GLOBAL_STEPS)
MIN_TUNE_ITERATIONS = 200  # probe runs of the automatic ρ take at least this many iterations
# With no iteration count, tolerance or limit given, a step iterates to this tolerance, at most
# this many iterations: a resting body meets it in a few iterations in either precision, and a
# stiff nearly incompressible cantilever settles within 2 % of linear FEM where 1e-2 left it 13 %
# too stiff (docs/design.md, "Convergence test"; it needs the limit at ν = 0.49).
DEFAULT_ITERATIONS = 64
DEFAULT_TOLERANCE = 1e-3
DEFAULT_MAX_ITERATIONS = 256


def positive_int(name: str, value, minimum: int = 1) -> int:
    """``value`` as an int >= minimum (Python or numpy integers; not bool, not float)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or int(value) < minimum:
        raise FrepdInputError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def time_step(dt) -> float:
    """``dt`` (s) as a positive finite float (Python or numpy real numbers)."""
    if isinstance(dt, bool) or not isinstance(dt, numbers.Real) or not math.isfinite(float(dt)) or dt <= 0:
        raise FrepdInputError(f"time step dt must be a positive finite number of seconds, got {dt!r}")
    return float(dt)


def parameter(name: str, value) -> float | str:
    """ρ in [0, 1) or γ in (0, 2), or "auto"."""
    if isinstance(value, str) and value == "auto":
        return value
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise FrepdInputError(f"solver parameter '{name}' must be 'auto' or a number, got {value!r}") from None
    lo, hi = (0.0, 1.0) if name == "rho" else (0.0, 2.0)
    if not (lo <= v < hi) or (name == "gamma" and v == 0):
        raise FrepdInputError(f"solver parameter '{name}' must lie in [{lo}, {hi}), got {v}")
    return v


def tolerance(value) -> float | None:
    """A relative gradient-norm tolerance in (0, 1), or None."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not 0.0 < float(value) < 1.0:
        raise FrepdInputError(f"tolerance must be a number in (0, 1) or None, got {value!r}")
    return float(value)


def method(value) -> str:
    """The name of a global step (``METHODS``)."""
    if not isinstance(value, str) or value not in GLOBAL_STEPS:
        raise FrepdInputError(f"unknown global step {value!r}; choose one of {', '.join(METHODS)}")
    return value


def _optional_int(name: str, value) -> int | None:
    return None if value is None else positive_int(name, value)


@dataclass(frozen=True)
class SolverOptions:
    """Every setting of :class:`frepd.solvers.pd.PDSolver`'s step, checked when made (a bad
    value raises FrepdInputError). Change one with ``dataclasses.replace(options, name=value)``.

    ``method``: the global step, one of ``METHODS``. ``iterations``: local/global iterations per
    step; with a ``tolerance`` the step instead stops once ‖∇ε‖ falls to ``tolerance`` times the
    larger of ‖∇ε₀‖ and the weight ‖(m_i g)‖ (N), after at most ``max_iterations`` (None:
    ``iterations``). Given none of the three, a step is tolerance-driven: ``tolerance``
    DEFAULT_TOLERANCE, ``max_iterations`` DEFAULT_MAX_ITERATIONS (``iterations``
    DEFAULT_ITERATIONS sizes the tuning probes); given ``iterations`` alone, exactly that many.
    ``check_every``: iterations between convergence checks.
    ``rho``/``gamma``: the Chebyshev ρ in [0, 1) and the relaxation γ in (0, 2), or "auto"
    (tuned, docs/design.md, "Global step"). ``delay``: plain iterations before a Chebyshev
    sequence starts. ``guard``: restart a diverging sequence from the best iterate with a
    smaller ρ (then γ); ``guard_window``: rising checks in a row that count as divergence.
    ``cg_iterations``: CG iterations per global step of ``cg``. ``tune_iterations``: iterations
    of the automatic ρ's probe runs (None: ``iterations``, at least 200). ``use_graph``: run the
    loop as one captured graph. ``history``: StepStats carry the objective (J) and gradient norm
    (N) of every check. ``coarse``: the affine coarse correction of the Jacobi-type steps (solids
    only). ``anderson``: the window of Anderson acceleration (0: off)."""

    method: str = "chebyshev"
    iterations: int | None = None
    rho: float | str = "auto"
    gamma: float | str = "auto"
    delay: int = 10
    guard: bool = True
    guard_window: int = 12
    cg_iterations: int = 10
    tune_iterations: int | None = None
    use_graph: bool = True
    check_every: int = 8
    tolerance: float | None = None
    max_iterations: int | None = None
    history: bool = False
    coarse: bool = True
    anderson: int = 0

    def __post_init__(self):
        if self.iterations is None and self.tolerance is None and self.max_iterations is None:
            object.__setattr__(self, "tolerance", DEFAULT_TOLERANCE)
            object.__setattr__(self, "max_iterations", DEFAULT_MAX_ITERATIONS)
        if self.iterations is None:
            object.__setattr__(self, "iterations", DEFAULT_ITERATIONS)
        checked = {
            "method": method(self.method),
            "iterations": positive_int("iterations", self.iterations),
            "rho": parameter("rho", self.rho),
            "gamma": parameter("gamma", self.gamma),
            "delay": positive_int("delay", self.delay, minimum=0),
            "guard": bool(self.guard),
            "guard_window": positive_int("guard_window", self.guard_window),
            "cg_iterations": positive_int("cg_iterations", self.cg_iterations),
            "tune_iterations": _optional_int("tune_iterations", self.tune_iterations),
            "use_graph": bool(self.use_graph),
            "check_every": positive_int("check_every", self.check_every),
            "tolerance": tolerance(self.tolerance),
            "max_iterations": _optional_int("max_iterations", self.max_iterations),
            "history": bool(self.history),
            "coarse": bool(self.coarse),
            "anderson": positive_int("anderson", self.anderson, minimum=0),
        }
        for name, value in checked.items():
            object.__setattr__(self, name, value)

    @classmethod
    def build(cls, method: str | None = None, iterations: int | None = None, **settings) -> SolverOptions:
        """Options from keyword settings (the fields' names); unknown names raise FrepdInputError."""
        unknown = sorted(set(settings) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise FrepdInputError(f"unknown solver setting(s) {', '.join(unknown)}")
        given = {"method": method, "iterations": iterations}
        return cls(**{k: v for k, v in given.items() if v is not None}, **settings)

    @property
    def step_type(self) -> type[GlobalStep]:
        """The class of the global step."""
        return GLOBAL_STEPS[self.method]

    @property
    def iteration_limit(self) -> int:
        """Iterations of a step: ``iterations``, or with a tolerance ``max_iterations`` (default
        ``iterations``)."""
        if self.tolerance is None or self.max_iterations is None:
            return self.iterations
        return self.max_iterations

    @property
    def probe_iterations(self) -> int:
        """Iterations of a probe run of the automatic ρ."""
        return max(self.iterations, MIN_TUNE_ITERATIONS) if self.tune_iterations is None else self.tune_iterations

    def coarse_for(self, step: type[GlobalStep] | GlobalStep, shells: bool) -> bool:
        """Whether steps of ``step`` take the coarse correction: the Jacobi-type ones (the reduced
        steps solve the global step exactly or by CG already), and not yet on models with shells."""
        return self.coarse and not step.reduced and not shells

    @property
    def tuning_kind(self) -> str:
        """The tuning kind of the global step (GlobalStep.tuning); with Anderson in place of the
        Chebyshev weights only γ matters (ρ = 0: "jacobi" instead of "spectrum", "none" instead
        of "direct")."""
        kind = self.step_type.tuning
        if self.anderson and self.step_type.chebyshev:
            kind = {"spectrum": "jacobi", "direct": "none"}.get(kind, kind)
        return kind
