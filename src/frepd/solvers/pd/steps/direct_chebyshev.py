"""Exact global step with Chebyshev acceleration of the local/global iteration."""

from frepd.solvers.pd.steps.direct import Direct


class DirectChebyshev(Direct):
    name = "direct+chebyshev"
    chebyshev = True
    tuning = "direct"
