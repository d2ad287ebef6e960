"""The global steps, one module each; a new global step is a new module listed here."""

from frepd.solvers.pd.steps.base import GlobalStep
from frepd.solvers.pd.steps.cg import ConjugateGradient
from frepd.solvers.pd.steps.chebyshev import Chebyshev
from frepd.solvers.pd.steps.direct import Direct
from frepd.solvers.pd.steps.direct_chebyshev import DirectChebyshev
from frepd.solvers.pd.steps.jacobi import Jacobi

GLOBAL_STEPS: dict[str, type[GlobalStep]] = {
    step.name: step for step in (Jacobi, Chebyshev, Direct, DirectChebyshev, ConjugateGradient)
}

__all__ = ["GLOBAL_STEPS", "GlobalStep"]
