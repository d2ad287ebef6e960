"""frepd: Projective Dynamics of functionally defined objects on CPU and GPU (NVIDIA Warp).

Model / State / Control / Solver::

    import frepd
    builder = frepd.ModelBuilder()
    builder.add_solid(vertices, tets, frepd.Material(youngs_modulus=1e5))
    model = builder.finalize(device="cpu")
    solver = frepd.PDSolver(model, method="chebyshev", iterations=64)
    a, b = model.state(), model.state()
    stats = solver.step(a, b, model.control(), dt=1 / 60)
"""

from frepd.errors import FrepdInputError
from frepd.physics.builder import ModelBuilder
from frepd.physics.materials import Material
from frepd.physics.model import Control, Model, State
from frepd.solvers.pd import METHODS, PDSolver, SolverOptions, StepStats

__version__ = "0.1.0"

__all__ = [
    "METHODS",
    "Control",
    "FrepdInputError",
    "Material",
    "Model",
    "ModelBuilder",
    "PDSolver",
    "SolverOptions",
    "State",
    "StepStats",
    "__version__",
]
