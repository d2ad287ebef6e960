"""Handles: vertex regions of an object held by soft attachments that follow keyframes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from frepd.geometry.patches import PatchObject
from frepd.scene.motion import motion_at
from frepd.scene.objects import region_vertices, rotation_matrix


@dataclass
class Handle:
    """A scene handle: its ``spec`` (the scene's ``[[objects.handles]]`` entry), the ``object``
    (index) it holds, its ``vertices`` (indices into that object), their world ``rest``
    positions (k×3, m) and the attachment ``slots`` the model gives it (empty until built)."""

    spec: object
    object: int
    vertices: np.ndarray
    rest: np.ndarray
    slots: range = field(default_factory=lambda: range(0))

    @property
    def centroid(self) -> np.ndarray:
        """Centre (3,) m of the rest positions: the point the handle turns about."""
        return self.rest.mean(axis=0)

    def targets(self, t: float) -> np.ndarray:
        """The vertex targets (k×3, m) at time ``t`` (s): the region moved rigidly by its keys."""
        move, turn = motion_at(self.spec.keys, t)
        centroid = self.centroid
        return (self.rest - centroid) @ rotation_matrix(turn).T + centroid + move

    def weight(self, t: float) -> float:
        """The attachment weight (N/m) at time ``t`` (s): 0 once it is released."""
        release = self.spec.release
        return 0.0 if release is not None and t > release else self.spec.weight


def scene_handles(scene, objects: list[PatchObject]) -> list[Handle]:
    """Every handle of ``scene`` on its world-space ``objects``, in the scene's order (slots empty)."""
    where = str(scene.path or "scene")
    handles = []
    for i, (spec, obj) in enumerate(zip(scene.objects, objects, strict=True)):
        for j, handle in enumerate(spec.handles):
            local = region_vertices(handle.region, obj.vertices, where, f"objects.{i}.handles.{j} ('{handle.name}')")
            handles.append(Handle(handle, i, local, obj.vertices[local]))
    return handles


def framing_points(objects: list[PatchObject], handles: list[Handle]) -> np.ndarray:
    """Points (M×3, m) a scene's automatic camera frames: the objects at rest and the handles at
    their keys."""
    return np.concatenate([o.vertices for o in objects] + [h.targets(k.t) for h in handles for k in h.spec.keys])
