"""Grabs: soft attachments a viewer takes and moves at run time, on a vertex or on a material
point of the free-form surface, held in the attachment slots a scene keeps spare for them."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from frepd.errors import FrepdInputError
from frepd.physics.model import Model

DEFAULT_GRAB_STIFFNESS = 1.0e4  # N/m per grabbed vertex


class Attachments:
    """The host copy of a model's soft attachments, in the order they were added (handles
    first, then the grab slots): ``vertices`` (A,, user's order), ``weights`` (A,, N/m) and
    ``targets`` (A×3, m)."""

    def __init__(self, model: Model):
        g = model.group("attachment")
        self.model = model
        self.vertices = model.attachment_vertices  # user's order, as set_attachments takes them
        self.weights = np.zeros(0) if g is None else g.weights.copy()
        self.targets = np.zeros((len(self.vertices), 3))

    def push_weights(self) -> None:
        """Hand the vertices and weights to the model (it rebuilds its matrix)."""
        if len(self.weights):
            self.model.set_attachments(self.vertices, self.weights)


@dataclass
class Grab:
    """A grab: its attachment ``slots`` (indices into the grab slots) holding ``vertices`` at
    ``target`` plus ``offsets`` (k×3) in the frame of the particles ``triangle`` (world axes
    when None), and for a point grab ``point`` = (object, patch, rest-space point)."""

    slots: list[int]
    vertices: np.ndarray
    offsets: np.ndarray
    triangle: np.ndarray | None
    point: tuple[int, int, np.ndarray] | None
    target: np.ndarray = field(default_factory=lambda: np.zeros(3))


def triangle_frame(corners: np.ndarray) -> np.ndarray:
    """Orthonormal frame (3×3, columns: first edge, in-plane normal to it, triangle normal) of a
    triangle's corners (3×3 m)."""
    e1, e2 = corners[1] - corners[0], corners[2] - corners[0]
    t = e1 / np.linalg.norm(e1)
    n = np.cross(e1, e2)
    n /= np.linalg.norm(n)
    return np.stack([t, np.cross(n, t), n], axis=1)


def barycentric(y: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (...×3) of ``y``'s projection onto the plane of each triangle
    ``corners`` (...×3×3)."""
    a, b, c = corners[..., 0, :], corners[..., 1, :], corners[..., 2, :]
    e1, e2, d = b - a, c - a, y - a
    dot = lambda u, v: np.einsum("...i,...i->...", u, v)  # noqa: E731
    d11, d12, d22, d1, d2 = dot(e1, e1), dot(e1, e2), dot(e2, e2), dot(d, e1), dot(d, e2)
    det = d11 * d22 - d12 * d12
    v, w = (d22 * d1 - d12 * d2) / det, (d11 * d2 - d12 * d1) / det
    return np.stack([1.0 - v - w, v, w], axis=-1)


def grab_weight(stiffness: float | None) -> float:
    """The weight (N/m) of a grab of ``stiffness`` (None: DEFAULT_GRAB_STIFFNESS)."""
    weight = DEFAULT_GRAB_STIFFNESS if stiffness is None else float(stiffness)
    if not np.isfinite(weight) or weight <= 0:
        raise FrepdInputError(f"grab: stiffness must be a positive number (N/m), got {stiffness!r}")
    return weight


class Grabs:
    """The grabs held in the attachment ``slots`` of ``attachments`` on the world-space
    ``objects`` (their particle ranges ``object_ranges``), with ``positions()`` giving the
    current particle positions (N×3, m). Targets are written to ``attachments.targets``; the
    caller hands them to the Control."""

    def __init__(self, attachments: Attachments, slots: range, objects: list, object_ranges: list[range],
                 device: str, positions: Callable[[], np.ndarray]):
        self.attachments, self.slots = attachments, slots
        self.objects, self.object_ranges, self.device = objects, object_ranges, device
        self.positions = positions
        self.used = [False] * len(slots)  # per grab slot
        self.held: dict[int, Grab] = {}  # by the grab's first slot
        self._fields: dict[int, object] = {}  # float64 PatchField per object, made for point grabs

    def clear(self) -> None:
        """Let go of every grab (weights 0; the caller pushes them)."""
        for slot in range(len(self.used)):
            self.used[slot] = False
            self.attachments.weights[self.slots.start + slot] = 0.0
        self.held.clear()

    def _take(self, count: int) -> list[int]:
        free = [s for s, used in enumerate(self.used) if not used]
        if not free:
            raise FrepdInputError(f"all {len(self.used)} grab slots are in use; release one first")
        if len(free) < count:
            raise FrepdInputError(f"{len(free)} of {len(self.used)} grab slots are free and this grab needs "
                                  f"{count}; release a grab first")
        return free[:count]

    def _hold(self, vertices, weights, offsets: np.ndarray, target, triangle: np.ndarray | None,
              point=None) -> int:
        """Attach ``vertices`` with ``weights`` (N/m) to ``target`` (3,) m plus their ``offsets``
        (k×3, in the frame of ``triangle``'s current positions, or in world axes when None);
        returns the grab's slot."""
        slots = self._take(len(vertices))
        grab = Grab(slots, np.asarray(vertices, np.int64), np.asarray(offsets, float), triangle, point)
        a = self.attachments
        for slot, vertex, weight in zip(slots, grab.vertices, weights, strict=True):
            self.used[slot] = True
            a.vertices[self.slots.start + slot] = int(vertex)
            a.weights[self.slots.start + slot] = float(weight)
        self.held[slots[0]] = grab
        a.push_weights()
        self.move(slots[0], target)
        return slots[0]

    def grab_vertex(self, vertex: int, target, stiffness: float | None, particle_count: int) -> int:
        """Attach particle ``vertex`` to ``target`` (3,) m with ``stiffness`` N/m; returns the slot."""
        if not 0 <= int(vertex) < particle_count:
            raise FrepdInputError(f"grab: vertex {vertex} does not exist (0..{particle_count - 1})")
        return self._hold([int(vertex)], [grab_weight(stiffness)], np.zeros((1, 3)), target, None)

    def grab_point(self, point, target, stiffness: float | None, patch: tuple[int, int] | None) -> int:
        """Attach the material point at ``point`` (3,) m to ``target``: see SceneSim.grab_point."""
        y = np.asarray(point, float).reshape(3)
        q = self.positions()
        if patch is None:
            patch = self._nearest_patch(y, q)
        o, p = int(patch[0]), int(patch[1])
        if not (0 <= o < len(self.objects) and 0 <= p < self.objects[o].patch_count):
            raise FrepdInputError(f"grab_point: patch {patch} does not exist")
        triangle = self.objects[o].triangles[p] + self.object_ranges[o].start
        share = np.clip(barycentric(y, q[triangle]), 0.0, None)  # a point off the triangle: its nearest side
        weights = grab_weight(stiffness) * share / share.sum()
        frame = triangle_frame(q[triangle])
        rest = self._rest_point(o, p, y, q)
        return self._hold(triangle, weights, (q[triangle] - y) @ frame, target, triangle, (o, p, rest))

    def _nearest_patch(self, y: np.ndarray, q: np.ndarray) -> tuple[int, int]:
        best = (np.inf, (0, 0))
        for o, (obj, r) in enumerate(zip(self.objects, self.object_ranges, strict=True)):
            corners = q[obj.triangles + r.start]  # P×3×3
            b = np.clip(barycentric(y, corners), 0.0, None)
            nearest = np.einsum("pk,pkj->pj", b / b.sum(axis=1, keepdims=True), corners)
            distance = np.linalg.norm(nearest - y, axis=1)
            if distance.min() < best[0]:
                best = (float(distance.min()), (o, int(np.argmin(distance))))
        return best[1]

    def _frame_of(self, o: int, p: int, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x₁, G) of patch ``p`` of object ``o``: Φ_p(X) = x₁ + G (X - X₁) at positions ``q``."""
        from frepd.geometry.field import PatchField

        if o not in self._fields:
            self._fields[o] = PatchField(self.objects[o], self.device, "float64")
        field, r = self._fields[o], self.object_ranges[o]
        field.update_frames(q[r.start:r.stop])
        origin, gradient = field.frames()
        return origin[p], gradient[p]

    def _rest_point(self, o: int, p: int, y: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Rest-space point X of patch ``p`` with Φ_p(X) = ``y`` at positions ``q``."""
        origin, gradient = self._frame_of(o, p, q)
        X1 = self.objects[o].vertices[self.objects[o].triangles[p, 0]]
        return X1 + np.linalg.solve(gradient, y - origin)

    def position(self, slot: int) -> np.ndarray:
        """Where the grabbed vertex or material point is now (3,) m."""
        grab = self.get(slot)
        q = self.positions()
        if grab.point is None:
            return q[grab.vertices[0]]
        o, p, rest = grab.point
        origin, gradient = self._frame_of(o, p, q)
        return origin + gradient @ (rest - self.objects[o].vertices[self.objects[o].triangles[p, 0]])

    def get(self, slot: int) -> Grab:
        """The grab held in ``slot``."""
        if slot not in self.held:
            raise FrepdInputError(f"grab slot {slot} is not in use")
        return self.held[slot]

    def _place(self, grab: Grab, q: np.ndarray | None) -> None:
        """Targets of a grab's vertices: its target plus the offsets in the triangle's frame now."""
        frame = np.eye(3) if grab.triangle is None else triangle_frame(q[grab.triangle])
        for slot, offset in zip(grab.slots, grab.offsets, strict=True):
            self.attachments.targets[self.slots.start + slot] = grab.target + frame @ offset

    def place_turning(self) -> None:
        """Turn the offsets of point grabs with their triangles (before each step)."""
        turning = [g for g in self.held.values() if g.triangle is not None]
        if turning:
            q = self.positions()
            for grab in turning:
                self._place(grab, q)

    def move(self, slot: int, target) -> None:
        """Move the target (3,) m of a grab."""
        grab = self.get(slot)
        grab.target = np.asarray(target, dtype=float).reshape(3)
        self._place(grab, None if grab.triangle is None else self.positions())

    def release(self, slot: int) -> None:
        """Let go of a grab (weights pushed)."""
        grab = self.held.pop(self.get(slot).slots[0])
        for s in grab.slots:
            self.used[s] = False
            self.attachments.weights[self.slots.start + s] = 0.0
        self.attachments.push_weights()

    def restore(self, used) -> None:
        """Each slot marked in ``used`` comes back as a vertex grab at its stored target (a point
        grab's turning offsets are not checkpointed: its three vertices stay held where they were)."""
        a, start = self.attachments, self.slots.start
        self.used = [bool(g) for g in used]
        self.held = {s: Grab([s], a.vertices[start + s: start + s + 1], np.zeros((1, 3)), None, None,
                             a.targets[start + s].copy())
                     for s, u in enumerate(self.used) if u}
