"""Look-at cameras, auto-framed on a scene's bounds by default."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from frepd.errors import FrepdInputError


@dataclass(frozen=True)
class Camera:
    """Pinhole camera: eye and target (m), up vector, vertical field of view (degrees)."""

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov: float = 40.0

    def __post_init__(self):
        if not (1.0 <= self.fov <= 170.0):
            raise FrepdInputError(f"camera field of view must lie in [1, 170] degrees, got {self.fov}")
        e, t = np.asarray(self.eye, float), np.asarray(self.target, float)
        if not (np.isfinite(e).all() and np.isfinite(t).all()) or np.linalg.norm(t - e) == 0:
            raise FrepdInputError("camera eye and target must be finite and distinct")

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(forward, right, up) unit vectors."""
        f = np.asarray(self.target, float) - np.asarray(self.eye, float)
        f /= np.linalg.norm(f)
        r = np.cross(f, np.asarray(self.up, float))
        if np.linalg.norm(r) < 1e-9:
            r = np.cross(f, [1.0, 0.0, 0.0] if abs(f[0]) < 0.9 else [0.0, 0.0, 1.0])
        r /= np.linalg.norm(r)
        return f, r, np.cross(r, f)

    @classmethod
    def framing(cls, lower, upper, fov: float = 40.0, direction=(0.55, 0.45, 1.0)) -> Camera:
        """A camera looking at the centre of the bounds [lower, upper] from ``direction``, far
        enough for the bounding sphere to fill the view."""
        lo, hi = np.asarray(lower, float), np.asarray(upper, float)
        center = 0.5 * (lo + hi)
        radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-3)
        d = np.asarray(direction, float)
        d /= np.linalg.norm(d)
        distance = 0.95 * radius / math.sin(math.radians(fov) / 2)
        return cls(tuple(center + d * distance), tuple(center), fov=fov)

    @classmethod
    def parse(cls, text: str) -> Camera:
        """'ex,ey,ez:tx,ty,tz[:fov]' → Camera."""
        try:
            parts = text.split(":")
            eye = tuple(float(v) for v in parts[0].split(","))
            target = tuple(float(v) for v in parts[1].split(","))
            fov = float(parts[2]) if len(parts) > 2 else 40.0
            if len(eye) != 3 or len(target) != 3:
                raise ValueError
        except (ValueError, IndexError):
            raise FrepdInputError(f"--camera must look like 'ex,ey,ez:tx,ty,tz[:fov]', got {text!r}") from None
        return cls(eye, target, fov=fov)
