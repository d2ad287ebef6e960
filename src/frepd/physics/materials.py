"""Materials in SI units and their Projective Dynamics weights.

Linear-elastic matching at small strain: ``‖G - R‖² ≈ ‖ε‖²`` and the distance of G to the
volume-preserving set is ``≈ (tr ε)²/3``, so the strain weight is ``2μV`` and the volume weight
``3λV`` (μ, λ Lamé parameters, V rest volume). The paper's raw stiffness ``s`` gives ``w = s·V``.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

from frepd.errors import FrepdInputError


def _finite(value) -> bool:
    """A finite real number (Python or numpy scalar), not a bool or a string."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def _positive(name: str, value: float | None, allow_none: bool = True) -> None:
    if value is None and allow_none:
        return
    if not _finite(value) or value <= 0:
        raise FrepdInputError(f"material field '{name}' must be a positive finite number, got {value!r}")


@dataclass(frozen=True)
class Material:
    """Elastic material of a solid or shell.

    Give either ``youngs_modulus`` (Pa) with ``poisson_ratio`` or a raw PD ``stiffness`` s (Pa,
    weight s·V of the strain constraint). ``density`` in kg/m³; ``thickness`` (m) for shells.
    ``strain_limits`` bound the singular values of G; ``volume_limits`` bound det G of the
    volume constraint (Poisson effect)."""

    youngs_modulus: float | None = None
    poisson_ratio: float = 0.3
    stiffness: float | None = None
    volume_stiffness: float | None = None
    density: float = 1000.0
    thickness: float = 0.01
    bending_stiffness: float | None = None
    strain_limits: tuple[float, float] = (1.0, 1.0)
    volume_limits: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self) -> None:
        if (self.youngs_modulus is None) == (self.stiffness is None):
            raise FrepdInputError("a material needs exactly one of 'youngs_modulus' or 'stiffness'")
        _positive("youngs_modulus", self.youngs_modulus)
        _positive("stiffness", self.stiffness)
        _positive("density", self.density, allow_none=False)
        _positive("thickness", self.thickness, allow_none=False)
        if self.volume_stiffness is not None and not (_finite(self.volume_stiffness) and self.volume_stiffness >= 0):
            raise FrepdInputError("material field 'volume_stiffness' must be a finite number >= 0")
        if self.bending_stiffness is not None and not (_finite(self.bending_stiffness) and self.bending_stiffness >= 0):
            raise FrepdInputError("material field 'bending_stiffness' must be a finite number >= 0")
        if not (_finite(self.poisson_ratio) and -1.0 < self.poisson_ratio < 0.5):
            raise FrepdInputError(
                f"material field 'poisson_ratio' must lie in (-1, 0.5), got {self.poisson_ratio!r}"
            )
        for name, limits in (("strain_limits", self.strain_limits), ("volume_limits", self.volume_limits)):
            lo, hi = limits if len(limits) == 2 else (math.nan, math.nan)
            if not (_finite(lo) and _finite(hi) and 0 <= lo <= 1 <= hi):
                raise FrepdInputError(f"material field '{name}' must satisfy 0 <= low <= 1 <= high, got {(lo, hi)}")

    @property
    def lame(self) -> tuple[float, float]:
        """(μ, λ) in Pa, from Young's modulus and Poisson ratio."""
        E, nu = self.youngs_modulus, self.poisson_ratio
        return E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))

    @property
    def strain_weight_density(self) -> float:
        """Strain-constraint weight per unit rest volume (Pa): 2μ, or the raw stiffness s."""
        return self.stiffness if self.stiffness is not None else 2.0 * self.lame[0]

    @property
    def volume_weight_density(self) -> float:
        """Volume-constraint weight per unit rest volume (Pa): 3λ, or the raw value, 0 = none."""
        if self.volume_stiffness is not None:
            return self.volume_stiffness
        if self.stiffness is not None:
            return 0.0
        return 3.0 * max(self.lame[1], 0.0)

    @property
    def bending_modulus(self) -> float:
        """Shell bending modulus (N·m): E t³ / (12 (1 - ν²)), or the raw value."""
        if self.bending_stiffness is not None:
            return self.bending_stiffness
        E = self.youngs_modulus if self.youngs_modulus is not None else self.stiffness
        return E * self.thickness**3 / (12.0 * (1.0 - self.poisson_ratio**2))
