"""PatchField: a patch object's arrays on a device, its deformation frames and evaluation."""

from __future__ import annotations

import numpy as np
import warp as wp

from frepd.geometry.patches import PatchObject
from frepd.precision import kernel_module, types_of


class PatchField:
    """The free-form surface of ``obj`` on ``device``: F', ∇F', heights, and the affine frames
    Φ of its patches updated from simulated positions (same vertex order as ``obj.vertices``)."""

    def __init__(self, obj: PatchObject, device: str = "cpu", precision: str = "float32"):
        obj.validate()
        self.obj = obj
        self.device = wp.get_device(device)
        self.precision = precision
        self.k = kernel_module("patches", precision)
        t = self.types = types_of(precision)
        order, offsets = obj.sorted_perturbations()
        centers, _, _ = obj.world_perturbations()
        _, _, normals = obj.frames()
        arr = lambda a, dt: wp.array(np.ascontiguousarray(a), dtype=dt, device=self.device)  # noqa: E731
        self.rest = arr(obj.vertices, t.Vec3)
        self.triangles = arr(obj.triangles.astype(np.int32), wp.vec3i)
        self.origins = arr(obj.vertices[obj.triangles[:, 0]], t.Vec3)
        self.normals = arr(normals, t.Vec3)
        self.heights = arr(obj.prism_heights(), t.Vec2)
        self.offsets = arr(offsets.astype(np.int32), wp.int32)
        self.centers = arr(centers[order].reshape(-1, 3), t.Vec3)
        self.shapes = arr(obj.shapes()[order].reshape(-1, 3, 3), t.Mat33)
        self.amplitudes = arr(obj.perturbations["amplitude"][order], t.Real)
        apex = obj.apex if obj.kind == "solid" else np.full(obj.patch_count, -1)
        self.apex = arr(apex.astype(np.int32), wp.int32)
        self.rest_inverse = arr(obj.frame_rest_inverse(), t.Mat33)
        n = obj.patch_count
        self.frame_origin = wp.zeros(n, dtype=t.Vec3, device=self.device)
        self.frame_gradient = wp.zeros(n, dtype=t.Mat33, device=self.device)
        self.frame_inverse = wp.zeros(n, dtype=t.Mat33, device=self.device)
        self.update_frames(self.rest)

    @property
    def field_arrays(self) -> list:
        """[centers, shapes, amplitudes]: the perturbation arrays (sorted by patch) that the patch kernels take
        after the CSR offsets."""
        return [self.centers, self.shapes, self.amplitudes]

    def update_frames(self, q: wp.array | np.ndarray) -> None:
        """Frames Φ of every patch from deformed positions q (N×3, m)."""
        if isinstance(q, np.ndarray):
            q = wp.array(q, dtype=self.types.Vec3, device=self.device)
        wp.launch(self.k.patch_frames, self.obj.patch_count, device=self.device,
                  inputs=[q, self.triangles, self.apex, self.rest_inverse],
                  outputs=[self.frame_origin, self.frame_gradient, self.frame_inverse])

    def frames(self) -> tuple[np.ndarray, np.ndarray]:
        """(x1 P×3, G P×3×3) of the current frames."""
        return self.frame_origin.numpy().astype(np.float64), self.frame_gradient.numpy().astype(np.float64)

    def _points(self, points: np.ndarray, patches: np.ndarray):
        t = self.types
        return (wp.array(np.asarray(points, np.float64).reshape(-1, 3), dtype=t.Vec3, device=self.device),
                wp.array(np.asarray(patches, np.int32).reshape(-1), dtype=wp.int32, device=self.device))

    def evaluate(self, points: np.ndarray, patches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """F' (K,) and ∇F' (K×3) at rest-space points, each in the given patch."""
        X, P = self._points(points, patches)
        values = wp.zeros(len(X), dtype=self.types.Real, device=self.device)
        grads = wp.zeros(len(X), dtype=self.types.Vec3, device=self.device)
        wp.launch(self.k.evaluate, len(X), device=self.device,
                  inputs=[X, P, self.origins, self.normals, self.offsets, *self.field_arrays],
                  outputs=[values, grads])
        return values.numpy().astype(np.float64), grads.numpy().astype(np.float64)

    def surface_heights(self, points: np.ndarray, patches: np.ndarray) -> np.ndarray:
        """Surface height h (K,, m) over points of the base triangles."""
        X, P = self._points(points, patches)
        out = wp.zeros(len(X), dtype=self.types.Real, device=self.device)
        wp.launch(self.k.heights_at, len(X), device=self.device,
                  inputs=[X, P, self.origins, self.normals, self.heights, self.offsets, *self.field_arrays],
                  outputs=[out])
        return out.numpy().astype(np.float64)
