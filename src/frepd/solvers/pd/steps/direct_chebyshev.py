"""Exact global step with Chebyshev acceleration of the local/global iteration."""

from frepd.solvers.pd.steps.direct import Direct


class DirectChebyshev(Direct):
    """The exact global step with Chebyshev acceleration; ρ from a probe of the direct solver's gradient decay."""

    name = "direct+chebyshev"
    chebyshev = True
    tuning = "direct"
