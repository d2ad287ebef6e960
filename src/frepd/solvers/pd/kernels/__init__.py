"""The PD solver's own Warp kernels, one module per job of a step (docs/design.md, "Architecture"):
``layout`` (the device-side ``sched``/``params`` layouts and the contact struct), ``prediction``,
``contact``, ``first_iterate``, ``residual`` (with friction), ``combine``, ``reductions`` (every
block sum), ``convergence`` (the check and its divergence guard), ``finish``, and the ``anderson``,
``coarse`` and ``spectrum`` kernels of the accelerations and the tuning. Like the shared kernels in
``frepd/kernels`` they are one source for both precisions: load them with :func:`load`."""

from types import ModuleType, SimpleNamespace

from frepd.precision import SOLVER_KERNELS, kernel_module


def load(name: str, precision: str) -> ModuleType:
    """The solver kernel module ``name`` (a file of this folder) compiled for ``precision``."""
    return kernel_module(f"{SOLVER_KERNELS}.{name}", precision)


STEP_JOBS = ("layout", "prediction", "contact", "first_iterate", "residual", "combine", "reductions", "convergence",
             "finish")


def step_kernels(precision: str) -> SimpleNamespace:
    """The modules of one step's jobs (STEP_JOBS) compiled for ``precision``, by job name."""
    return SimpleNamespace(**{job: load(job, precision) for job in STEP_JOBS})
