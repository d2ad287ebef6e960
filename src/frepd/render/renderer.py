"""Renderers on one Warp source for CPU and CUDA: :class:`PatchRenderer` ray casts the exact
free-form surface, :class:`MeshRenderer` a triangle mesh (the tessellation, or plain meshes)."""

from __future__ import annotations

import math
import time

import numpy as np
import warp as wp

from frepd.errors import FrepdInputError
from frepd.geometry.field import PatchField
from frepd.precision import kernel_module
from frepd.render.camera import Camera
from frepd.render.output import check_image_size

PALETTE = np.array([[0.85, 0.45, 0.30], [0.30, 0.55, 0.85], [0.45, 0.75, 0.40], [0.85, 0.75, 0.30]])


# Anti-aliasing of pictures by default: a 2×2 grid of rays per pixel.
DEFAULT_SUPERSAMPLE = 2
MAX_SUPERSAMPLE = 8  # rays per pixel side


def _check_image(width: int, height: int, supersample: int) -> None:
    check_image_size(width, height, names=("width", "height"))
    if not (isinstance(supersample, int) and 1 <= supersample <= MAX_SUPERSAMPLE):
        raise FrepdInputError(f"supersample must be an integer in [1, {MAX_SUPERSAMPLE}] (rays per pixel side), "
                              f"got {supersample!r}")


class _Renderer:
    def __init__(self, device, precision: str, ground: float | None, shadows: bool):
        self.device = wp.get_device(device)
        self.precision = precision
        self.k = kernel_module("render", precision)
        self.ground = ground
        self.shadows = shadows
        self.last_ms = 0.0

    def _view(self, camera: Camera, lower: np.ndarray, upper: np.ndarray):
        t = self.k.T
        f, r, u = camera.basis()
        view = self.k.View()
        view.eye, view.forward, view.right, view.up = (t.Vec3(*np.asarray(v, float)) for v in (camera.eye, f, r, u))
        view.tan_half = t.Real(math.tan(math.radians(camera.fov) / 2))
        light = np.array([0.0, 1.0, 0.0]) - 0.6 * f + 0.35 * r  # key light above, behind the camera
        view.light = t.Vec3(*(light / np.linalg.norm(light)))
        view.has_ground = int(self.ground is not None)
        view.ground = t.Real(self.ground if self.ground is not None else 0.0)
        view.checker = t.Real(max(float(np.max(upper - lower)) / 6.0, 1e-3))
        view.shadows = int(self.shadows)
        view.eps = t.Real(2e-3 * max(float(np.linalg.norm(upper - lower)), 1e-3))
        return view

    def _launch(self, kernel, inputs, width, height, supersample):
        _check_image(width, height, supersample)
        image = wp.zeros((height, width), dtype=wp.vec3f, device=self.device)
        depth = wp.zeros((height, width), dtype=wp.float32, device=self.device)
        wp.synchronize_device(self.device)
        t0 = time.perf_counter()
        wp.launch(kernel, (height, width), inputs=[*inputs, supersample, width, height], outputs=[image, depth],
                  device=self.device)
        wp.synchronize_device(self.device)
        self.last_ms = 1e3 * (time.perf_counter() - t0)
        rgb = np.clip(image.numpy(), 0.0, 1.0)
        d = depth.numpy().astype(np.float64)
        d[d >= 1e29] = np.inf
        return (rgb * 255 + 0.5).astype(np.uint8), d


class PatchRenderer(_Renderer):
    """Exact ray caster of one or more PatchFields (their current frames)."""

    def __init__(self, fields: list[PatchField], colors=None, ground: float | None = None, shadows: bool = True,
                 device: str = "cpu", precision: str = "float32"):
        if fields:
            device, precision = fields[0].device, fields[0].precision
        super().__init__(device, precision, ground, shadows)
        self.fields = fields
        self.colors = colors
        self._build()

    def _build(self) -> None:
        """Concatenate the fields' arrays (one scene) and build the BVH over prism bounds."""
        t, dev = self.k.T, self.device
        shapes = {"rest": (0, 3), "normals": (0, 3), "heights": (0, 2), "centers": (0, 3), "shapes": (0, 3, 3),
                  "amplitudes": (0,)}
        cat = lambda name: np.concatenate([np.zeros(shapes[name])] + [getattr(f, name).numpy()  # noqa: E731
                                                                      for f in self.fields])
        vert_offsets = np.cumsum([0] + [len(f.obj.vertices) for f in self.fields])
        pert_offsets = np.cumsum([0] + [len(f.amplitudes) for f in self.fields])
        tris = np.concatenate([np.zeros((0, 3), np.int64)]
                              + [f.obj.triangles + vert_offsets[i] for i, f in enumerate(self.fields)])
        offsets = np.concatenate([f.offsets.numpy()[:-1] + pert_offsets[i] for i, f in enumerate(self.fields)]
                                 + [[pert_offsets[-1]]])
        colors = np.concatenate([np.zeros((0, 3))] + [np.tile(self._color(i), (f.obj.patch_count, 1))
                                                      for i, f in enumerate(self.fields)])
        arr = lambda a, dt: wp.array(np.ascontiguousarray(a), dtype=dt, device=dev)  # noqa: E731
        s = self.scene = self.k.PatchScene()
        s.rest, s.triangles = arr(cat("rest"), t.Vec3), arr(tris.astype(np.int32), wp.vec3i)
        s.normals, s.heights = arr(cat("normals"), t.Vec3), arr(cat("heights"), t.Vec2)
        s.offsets = arr(offsets.astype(np.int32), wp.int32)
        s.centers, s.shapes = arr(cat("centers").reshape(-1, 3), t.Vec3), arr(cat("shapes").reshape(-1, 3, 3), t.Mat33)
        s.amplitudes = arr(cat("amplitudes"), t.Real)
        s.colors = arr(colors, t.Vec3)
        s.count = len(tris)
        self.patch_count = len(tris)
        slots = max(len(tris), 1)  # an empty scene keeps one parked box so the BVH is valid
        s.frame_origin = wp.zeros(slots, dtype=t.Vec3, device=dev)
        s.frame_inverse = wp.zeros(slots, dtype=t.Mat33, device=dev)
        self.frame_gradient = wp.zeros(slots, dtype=t.Mat33, device=dev)
        self.lowers = wp.full(slots, wp.vec3f(1e30, 1e30, 1e30), dtype=wp.vec3f, device=dev)
        self.uppers = wp.full(slots, wp.vec3f(1e30, 1e30, 1e30), dtype=wp.vec3f, device=dev)
        self._gather_frames()
        self.bvh = wp.Bvh(self.lowers, self.uppers)
        s.bvh = self.bvh.id

    def _color(self, i: int) -> np.ndarray:
        if self.colors is not None:
            return np.asarray(self.colors[i], float)
        return PALETTE[i % len(PALETTE)]

    def _gather_frames(self) -> None:
        start = 0
        s = self.scene
        for f in self.fields:
            n = f.obj.patch_count
            wp.copy(s.frame_origin, f.frame_origin, dest_offset=start, count=n)
            wp.copy(s.frame_inverse, f.frame_inverse, dest_offset=start, count=n)
            wp.copy(self.frame_gradient, f.frame_gradient, dest_offset=start, count=n)
            start += n
        if self.patch_count == 0:
            return
        wp.launch(self.k.prism_bounds, self.patch_count, device=self.device,
                  inputs=[s.rest, s.triangles, s.normals, s.heights, s.frame_origin, self.frame_gradient],
                  outputs=[self.lowers, self.uppers])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """World bounds (m) of every deformed prism; the unit cube for an empty scene."""
        lo, hi = self.lowers.numpy().astype(float), self.uppers.numpy().astype(float)
        keep = np.all(lo < 1e29, axis=1)
        if not keep.any():
            return np.zeros(3), np.ones(3)
        return lo[keep].min(axis=0), hi[keep].max(axis=0)

    def render(self, width: int = 640, height: int = 480, camera: Camera | None = None,
               supersample: int = DEFAULT_SUPERSAMPLE):
        """Image (H×W×3 uint8) and depth (H×W, ray distance in m, inf where nothing is hit)
        of the fields under their current frames; the BVH is refit first. Each pixel averages
        supersample × supersample rays (1 = one ray through its centre; 2, the default,
        anti-aliases pictures; video callers choose); its depth is the nearest of their hits."""
        self._gather_frames()
        self.bvh.refit()
        lower, upper = self.bounds()
        camera = camera or Camera.framing(lower, upper)
        return self._launch(self.k.render_patches, [self.scene, self._view(camera, lower, upper)], width, height,
                            supersample)


class MeshRenderer(_Renderer):
    """Ray caster of a triangle mesh (wp.Mesh, refit when its points move)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None,
                 device: str = "cpu", precision: str = "float32", color=PALETTE[0], ground: float | None = None,
                 shadows: bool = True):
        super().__init__(device, precision, ground, shadows)
        t = self.k.T
        self.faces = np.asarray(faces, dtype=np.int32)
        self.points = wp.array(np.asarray(vertices, np.float32), dtype=wp.vec3f, device=self.device)
        self.mesh = wp.Mesh(points=self.points, indices=wp.array(self.faces.reshape(-1), dtype=wp.int32,
                                                                  device=self.device)) if len(faces) else None
        self.normals = wp.zeros(len(vertices), dtype=t.Vec3, device=self.device)
        self.face_colors = wp.array(np.tile(color, (max(len(faces), 1), 1)), dtype=t.Vec3, device=self.device)
        self.update(vertices, normals)

    def update(self, vertices: np.ndarray, normals: np.ndarray | None = None) -> None:
        """Move the mesh's vertices (V×3, m); vertex normals default to area-weighted ones."""
        import trimesh

        v = np.asarray(vertices, np.float64)
        if normals is None and len(self.faces):
            normals = trimesh.Trimesh(v, self.faces, process=False).vertex_normals
        self.points.assign(v.astype(np.float32))
        if normals is not None:
            self.normals.assign(np.asarray(normals, np.float64))
        if self.mesh is not None:
            self.mesh.refit()

    def render(self, width: int = 640, height: int = 480, camera: Camera | None = None,
               supersample: int = DEFAULT_SUPERSAMPLE):
        """Image and depth as :meth:`PatchRenderer.render`."""
        pts = self.points.numpy()
        lower, upper = (pts.min(axis=0), pts.max(axis=0)) if len(pts) else (np.zeros(3), np.ones(3))
        camera = camera or Camera.framing(lower, upper)
        mesh_id = self.mesh.id if self.mesh is not None else 0
        inputs = [mesh_id, int(self.mesh is not None), self.normals, self.face_colors,
                  self._view(camera, lower, upper)]
        return self._launch(self.k.render_mesh, inputs, width, height, supersample)
