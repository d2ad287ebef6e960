"""The global steps, one module each. A new global step is a new module here (a GlobalStep
subclass) and one line in STEPS."""

import importlib

from frepd.solvers.pd.steps.base import GlobalStep

# (module of this package, its GlobalStep class), in the order METHODS lists them
STEPS = (
    ("jacobi", "Jacobi"),
    ("chebyshev", "Chebyshev"),
    ("direct", "Direct"),
    ("direct_chebyshev", "DirectChebyshev"),
    ("cg", "ConjugateGradient"),
)

GLOBAL_STEPS: dict[str, type[GlobalStep]] = {
    step.name: step
    for step in (getattr(importlib.import_module(f"{__name__}.{module}"), name) for module, name in STEPS)
}

__all__ = ["GLOBAL_STEPS", "GlobalStep"]
