"""Solvers: Projective Dynamics with selectable global steps, and their parameters."""
