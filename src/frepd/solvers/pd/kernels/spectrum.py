"""Vector updates of the Lanczos iteration that bounds the spectrum of D⁻¹A on the device
(frepd.solvers.parameters.jacobi_spectrum); the matrix products are Warp's ``bsr_mv``."""

import warp as wp

from frepd.precision import scalar_types

T = scalar_types(__name__)
Real = T.Real


@wp.kernel
def subtract_scaled(w: wp.array(dtype=Real), v: wp.array(dtype=Real), alpha: Real):
    """w ← w − α v (orthogonalise the new Lanczos vector against the current one)."""
    i = wp.tid()
    w[i] = w[i] - alpha * v[i]


@wp.kernel
def scale(w: wp.array(dtype=Real), factor: Real):
    """w ← factor · w (normalise the new Lanczos vector)."""
    i = wp.tid()
    w[i] = factor * w[i]
