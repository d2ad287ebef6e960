"""Automatic framing: a camera that shows a scene's objects, the ground under them and the
tools that move through it."""

from __future__ import annotations

import numpy as np

from frepd.render.camera import Camera

MARGIN = 1.3  # the framed box grows by this factor about its centre: room to move and settle


def collider_reach(collider) -> float:
    """Radius (m) of a ball about a sphere, box or capsule collider's centre that holds it."""
    if collider.kind == "sphere":
        return collider.radius
    if collider.kind == "box":
        return float(np.linalg.norm(collider.half_extents))
    return collider.radius + collider.half_height


def framed_camera(points: np.ndarray, tools=(), ground: float | None = None, fov: float = 40.0,
                  direction=(-0.7, 0.5, -1.0)) -> Camera:
    """A camera looking from ``direction`` at ``points`` (M×3, m) and the moving ``tools``
    (sphere, box and capsule colliders with a ``center``; static colliders may be large, so they
    are left out), their box grown by MARGIN and reaching down to a ``ground`` height (m) unless
    it lies far below; ``fov`` in degrees."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    for tool in tools:
        reach = collider_reach(tool)
        lo = np.minimum(lo, np.asarray(tool.center) - reach)
        hi = np.maximum(hi, np.asarray(tool.center) + reach)
    center, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    lo, hi = center - MARGIN * half, center + MARGIN * half
    if ground is not None:
        lo[1] = max(ground, lo[1] - 0.5 * (hi - lo).max())
    return Camera.framing(lo, hi, fov=fov, direction=direction)


def lowest_reach(obj, positions: list[np.ndarray], device: str = "cpu") -> float:
    """The lowest height y (m) that the free-form surface of ``obj`` (a PatchObject) can reach at
    any of ``positions`` (each N×3, m): the lowest corner of each patch's prism from the depth of
    its dents to the height of its bumps (:meth:`~frepd.geometry.patches.PatchObject.surface_reach`),
    carried by that frame's affine patch deformation."""
    from frepd.geometry.field import PatchField

    reach = obj.surface_reach()
    _, _, normal = obj.frames()
    rest = obj.vertices[obj.triangles]  # P×3×3
    corners = np.concatenate([rest - reach[:, None, :1] * normal[:, None], rest + reach[:, None, 1:] * normal[:, None]],
                             axis=1)  # P×6×3: the prism's corners
    field = PatchField(obj, device)
    lowest = np.inf
    for q in positions:
        field.update_frames(np.ascontiguousarray(q))
        origin, gradient = field.frames()  # Φ_p(X) = x₁ + G (X - X₁)
        world = origin[:, None] + np.einsum("pij,pkj->pki", gradient, corners - rest[:, :1])
        lowest = min(lowest, float(world[..., 1].min()))
    return lowest
