"""Pictures of a simulated scene: its objects ray cast exactly (or their tessellation), the
sphere, box and capsule colliders drawn as meshes where they are at that time and merged by
depth, a checkerboard ground plane, one camera."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from frepd.render.camera import Camera
from frepd.render.renderer import DEFAULT_SUPERSAMPLE

TOOL_COLOR = (0.6, 0.62, 0.66)


def collider_mesh(c) -> tuple[np.ndarray, np.ndarray] | None:
    """A triangle mesh (vertices m, faces) of a sphere, box or capsule collider in its own frame;
    None for other kinds (they are not drawn)."""
    import trimesh

    if c.kind == "sphere":
        m = trimesh.creation.icosphere(subdivisions=3, radius=c.radius)
    elif c.kind == "box":
        m = trimesh.creation.box(extents=2 * np.asarray(c.half_extents))
        m.unmerge_vertices()  # flat faces: no normals shared across the edges
    elif c.kind == "capsule":
        m = trimesh.creation.capsule(height=2 * c.half_height, radius=c.radius, count=[24, 24])
        m.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # z axis → y axis
    else:
        return None
    return np.asarray(m.vertices), np.asarray(m.faces)


def merge(meshes: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One mesh (vertices, faces, normals) of several."""
    offsets = np.cumsum([0] + [len(m[0]) for m in meshes])[:-1]
    return (np.concatenate([m[0] for m in meshes]),
            np.concatenate([m[1] + o for m, o in zip(meshes, offsets, strict=True)]),
            np.concatenate([m[2] for m in meshes]))


@dataclass(frozen=True)
class Tool:
    """A collider to draw: its mesh (``vertices`` m in its own frame, ``faces``) and its
    ``pose(t)`` → (rotation 3×3, centre (3,) m) at time t (s)."""

    vertices: np.ndarray
    faces: np.ndarray
    pose: Callable[[float], tuple[np.ndarray, np.ndarray]]

    def placed(self, t: float) -> np.ndarray:
        """The vertices (V×3, m) in the world at time ``t`` (s)."""
        rotation, center = self.pose(t)
        return self.vertices @ rotation.T + center


@dataclass(frozen=True)
class PictureSettings:
    """What a picture looks like: ``width`` × ``height`` pixels, ``mode`` "exact" (ray cast the
    free-form surface) or "mesh" (its level-``level`` tessellation), ``supersample`` rays per
    pixel side (1 = one ray per pixel) and the ``ground`` height (m; None: no ground drawn)."""

    width: int
    height: int
    mode: str = "exact"
    level: int = 3
    supersample: int = DEFAULT_SUPERSAMPLE
    ground: float | None = None


class Pictures:
    """Renders frames of ``objects`` (world-space PatchObjects at rest; ``object_ranges`` are
    their particle ranges in the positions) with ``camera``, ``settings`` and the colliders
    ``tools`` on ``device``."""

    def __init__(self, objects: list, object_ranges: list[range], camera: Camera, settings: PictureSettings,
                 tools: list[Tool] = (), device: str = "cpu"):
        from frepd.geometry.field import PatchField
        from frepd.geometry.tessellate import Tessellator
        from frepd.render.renderer import MeshRenderer, PatchRenderer

        self.object_ranges, self.camera, self.settings, self.tools = object_ranges, camera, settings, list(tools)
        self.fields = [PatchField(o, device, "float32") for o in objects]
        if settings.mode == "exact":
            self.renderer = PatchRenderer(self.fields, ground=settings.ground)
        else:
            self.tessellators = [Tessellator(f, settings.level) for f in self.fields]
            V, F, N = self._meshes(np.concatenate([o.vertices for o in objects]))
            self.renderer = MeshRenderer(V, F, N, device=device, ground=settings.ground)
        self.tool_renderer = None
        if self.tools:
            V, F = self._tool_mesh(0.0)
            self.tool_renderer = MeshRenderer(V, F, device=device, color=TOOL_COLOR, shadows=False)
        self.last_ms = 0.0
        self._tessellators: dict[int, list] = {}

    def _meshes(self, q: np.ndarray):
        return merge([t.mesh(q[r.start:r.stop]) for t, r in zip(self.tessellators, self.object_ranges, strict=True)])

    def _tool_mesh(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        offsets = np.cumsum([0] + [len(tool.vertices) for tool in self.tools])[:-1]
        return (np.concatenate([tool.placed(t) for tool in self.tools]),
                np.concatenate([tool.faces + o for tool, o in zip(self.tools, offsets, strict=True)]))

    def render(self, q: np.ndarray, t: float) -> np.ndarray:
        """The picture (H×W×3 uint8) of positions ``q`` (N×3, m) at time ``t`` (s)."""
        start = time.perf_counter()
        s = self.settings
        if s.mode == "exact":
            for f, r in zip(self.fields, self.object_ranges, strict=True):
                f.update_frames(np.ascontiguousarray(q[r.start:r.stop]))
        else:
            V, _, N = self._meshes(q)
            self.renderer.update(V, N)
        image, depth = self.renderer.render(s.width, s.height, self.camera, s.supersample)
        if self.tool_renderer is not None:
            self.tool_renderer.update(self._tool_mesh(t)[0])
            tool_image, tool_depth = self.tool_renderer.render(s.width, s.height, self.camera, s.supersample)
            front = tool_depth < depth
            image = image.copy()
            image[front] = tool_image[front]
        self.last_ms = 1e3 * (time.perf_counter() - start)
        return image

    def surfaces(self, q: np.ndarray, level: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Tessellated (vertices, faces, normals) of every object at positions ``q`` (N×3, m)."""
        from frepd.geometry.tessellate import Tessellator

        if level not in self._tessellators:
            self._tessellators[level] = [Tessellator(f, level) for f in self.fields]
        return [t.mesh(q[r.start:r.stop]) for t, r in zip(self._tessellators[level], self.object_ranges,
                                                          strict=True)]
