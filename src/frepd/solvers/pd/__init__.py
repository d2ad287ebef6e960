"""Projective Dynamics solver (Bouaziz et al. 2014) with selectable global steps:
``jacobi`` (relaxed), ``chebyshev`` (Wang 2015), ``direct`` (prefactorised sparse LU),
``direct+chebyshev`` and ``cg`` (Warp's Jacobi-preconditioned conjugate gradients, warm-started).

Modules: ``solver`` (PDSolver: the step's phases), ``options`` (SolverOptions, the settings),
``plan`` (what one loop call does, the device parameters), ``iteration`` (the launches of each
job), ``buffers``, ``kernels`` (the solver's Warp kernels, one module per job), ``steps`` (one
module per global step), ``local_step`` (constraint projections from the table of kinds),
``tuning`` (automatic ρ, γ and the tuning key) with ``tuning_cache``, ``stats`` (StepStats),
``launches`` (recorded launches, graph cache), ``anderson`` and ``coarse`` (accelerations)."""

from frepd.solvers.pd.options import METHODS, SolverOptions
from frepd.solvers.pd.solver import PDSolver
from frepd.solvers.pd.stats import StepStats

__all__ = ["METHODS", "PDSolver", "SolverOptions", "StepStats"]
