"""SceneSim: a validated scene turned into a model, a solver and a state that advance frame by
frame, with handles and moving colliders following their keys, and grab slots for viewers."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from frepd.errors import FrepdInputError
from frepd.physics.builder import ModelBuilder
from frepd.physics.materials import Material
from frepd.render.camera import Camera
from frepd.scene.objects import build_object, named_source, region_vertices, rotation_matrix, transformed
from frepd.scene.schema import Scene
from frepd.solvers.pd import PDSolver, StepStats

DEFAULT_GRAB_STIFFNESS = 1.0e4  # N/m per grabbed vertex


class StepFailed(RuntimeError):  # noqa: N818 (the interface's name)
    """A PD step reported failure: ``frame`` (the frame being computed), ``step`` (0-based
    substep of it) and the solver's ``reason``."""

    def __init__(self, frame: int, step: int, reason: str):
        super().__init__(f"the solver failed at frame {frame}, step {step}: {reason}")
        self.frame, self.step, self.reason = frame, step, reason


def motion_at(keys, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(translation m, rotation degrees xyz) of a key list at time ``t`` (s): linear between
    keys, starting from rest at t = 0 unless the first key is at 0, held after the last."""
    times = [k.t for k in keys]
    moves = [np.asarray(k.translate, float) for k in keys]
    turns = [np.asarray(k.rotate_deg, float) for k in keys]
    if not keys or times[0] > 0:
        times, moves, turns = [0.0, *times], [np.zeros(3), *moves], [np.zeros(3), *turns]
    move = np.stack([np.interp(t, times, [m[a] for m in moves]) for a in range(3)])
    turn = np.stack([np.interp(t, times, [r[a] for r in turns]) for a in range(3)])
    return move, turn


@dataclass
class _Grab:
    """A grab: its attachment ``slots`` (indices into the grab slots) holding ``vertices`` at
    ``target`` plus ``offsets`` (k×3) in the frame of the particles ``triangle`` (world axes
    when None), and for a point grab ``point`` = (object, patch, rest-space point)."""

    slots: list[int]
    vertices: np.ndarray
    offsets: np.ndarray
    triangle: np.ndarray | None
    point: tuple[int, int, np.ndarray] | None
    target: np.ndarray = field(default_factory=lambda: np.zeros(3))


def _triangle_frame(corners: np.ndarray) -> np.ndarray:
    """Orthonormal frame (3×3, columns: first edge, in-plane normal to it, triangle normal) of a
    triangle's corners (3×3 m)."""
    e1, e2 = corners[1] - corners[0], corners[2] - corners[0]
    t = e1 / np.linalg.norm(e1)
    n = np.cross(e1, e2)
    n /= np.linalg.norm(n)
    return np.stack([t, np.cross(n, t), n], axis=1)


def _barycentric(y: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (...×3) of ``y``'s projection onto the plane of each triangle
    ``corners`` (...×3×3)."""
    a, b, c = corners[..., 0, :], corners[..., 1, :], corners[..., 2, :]
    e1, e2, d = b - a, c - a, y - a
    dot = lambda u, v: np.einsum("...i,...i->...", u, v)  # noqa: E731
    d11, d12, d22, d1, d2 = dot(e1, e1), dot(e1, e2), dot(e2, e2), dot(d, e1), dot(d, e2)
    det = d11 * d22 - d12 * d12
    v, w = (d22 * d1 - d12 * d2) / det, (d11 * d2 - d12 * d1) / det
    return np.stack([1.0 - v - w, v, w], axis=-1)


def _material(spec) -> Material:
    fields = spec.model_dump()
    return Material(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in fields.items()})


class SceneSim:
    """A scene, simulated. Attributes: ``model``, ``solver``, ``state``, ``control``, ``objects``
    (world-space PatchObjects), ``object_ranges`` (particle range per object), ``time`` (s),
    ``frame``, ``dt`` (s per PD step), ``camera``, ``ground`` (height of a ground plane, or
    None). ``grab_slots`` soft attachments are reserved for :meth:`grab`."""

    def __init__(self, scene: Scene, device: str | None = None, grab_slots: int = 0):
        self.scene = scene
        sim = scene.simulation
        where = str(scene.path or "scene")
        self.device = device or ("cpu" if sim.device == "auto" else sim.device)
        self.fps, self.substeps, self.dt = sim.fps, sim.substeps, sim.step_dt
        builder = ModelBuilder(gravity=sim.gravity, damping=sim.damping)
        self.objects, self.object_ranges, self.handles = [], [], []
        velocities = []
        base = scene.base_dir
        for i, spec in enumerate(scene.objects):
            key = f"objects.{i}"
            obj = build_object(spec, base, where, key)
            particles = obj.add_to(builder, _material(spec.material))
            self.objects.append(obj)
            self.object_ranges.append(particles)
            velocities.append(np.tile(np.asarray(spec.velocity, float), (len(particles), 1)))
            for j, pin in enumerate(spec.pins):
                builder.pin(region_vertices(pin.region, obj.vertices, where, f"{key}.pins.{j} ('{pin.name}')")
                            + particles.start)
            for j, handle in enumerate(spec.handles):
                local = region_vertices(handle.region, obj.vertices, where, f"{key}.handles.{j} ('{handle.name}')")
                slots = builder.add_attachment(local + particles.start, handle.weight)
                rest = obj.vertices[local]
                self.handles.append({"spec": handle, "slots": slots, "rest": rest, "centroid": rest.mean(axis=0)})
        self.grab_slots = builder.add_attachment(np.zeros(grab_slots, np.int64), 1.0) if grab_slots else range(0)
        self.colliders = scene.colliders
        self.ground = None
        for i, collider in enumerate(scene.colliders):
            self._add_collider(builder, collider, base, where, f"colliders.{i}")
        self.model = builder.finalize(device=self.device, precision=sim.precision)
        self.solver = self._make_solver()
        g = self.model.group("attachment")
        self._attach_vertices = self.model.attachment_vertices  # user's order, as set_attachments takes them
        self._attach_weights = np.zeros(0) if g is None else g.weights.copy()
        self._attach_targets = np.zeros((len(self._attach_vertices), 3))
        for h in self.handles:
            self._attach_targets[h["slots"].start: h["slots"].stop] = h["rest"]
        self._grabbed = [False] * grab_slots  # per grab slot: in use
        self._grabs: dict[int, _Grab] = {}  # by the grab's first slot
        self._fields: dict[int, object] = {}  # float64 PatchField per object, made for point grabs
        self._initial_velocity = np.concatenate(velocities)
        self.parameters: tuple[float, float] | None = None
        self.camera = self._camera()
        self.reset()

    # -- building -------------------------------------------------------------------------
    def _add_collider(self, builder: ModelBuilder, c, base, where: str, key: str) -> None:
        if c.kind == "ground":
            builder.add_ground(c.height, c.normal, c.friction)
            if self.ground is None and np.allclose(np.asarray(c.normal) / np.linalg.norm(c.normal), (0, 1, 0)):
                self.ground = c.height
        elif c.kind == "sphere":
            builder.add_sphere(c.center, c.radius, c.friction)
        elif c.kind == "box":
            builder.add_box(c.center, c.half_extents, rotation_matrix(c.rotate_deg), c.friction)
        elif c.kind == "capsule":
            builder.add_capsule(c.center, c.radius, c.half_height, rotation_matrix(c.rotate_deg), c.friction)
        else:
            from frepd.io.meshes import load_surface

            path = Path(c.source) if Path(c.source).is_absolute() else base / c.source
            with named_source(where, f"{key}.source"):
                V, F = load_surface(path)
            V = transformed(V, c.transform)
            builder.add_mesh_collider(V, F, c.friction, query_radius=float(np.ptp(V, axis=0).max()))

    def _make_solver(self) -> PDSolver:
        return PDSolver(self.model, self.scene.solver.options())

    def _camera(self) -> Camera:
        c = self.scene.camera
        if c.eye is not None:
            return Camera(tuple(c.eye), tuple(c.target), tuple(c.up), c.fov)
        # the objects at rest and the handles at their keys
        V = np.concatenate([o.vertices for o in self.objects]
                           + [self._handle_targets(h, k.t) for h in self.handles for k in h["spec"].keys])
        lo, hi = V.min(axis=0), V.max(axis=0)
        for collider in self.colliders:  # moving tools are framed too (static colliders may be large)
            if getattr(collider, "keys", None):
                reach = {"sphere": lambda k: k.radius, "box": lambda k: float(np.linalg.norm(k.half_extents)),
                         "capsule": lambda k: k.radius + k.half_height}[collider.kind](collider)
                lo = np.minimum(lo, np.asarray(collider.center) - reach)
                hi = np.maximum(hi, np.asarray(collider.center) + reach)
        center, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        lo, hi = center - 1.3 * half, center + 1.3 * half  # room to move and settle
        if self.ground is not None:  # down to the ground, unless it lies far below
            lo[1] = max(self.ground, lo[1] - 0.5 * (hi - lo).max())
        return Camera.framing(lo, hi, fov=c.fov, direction=c.direction)

    # -- state ----------------------------------------------------------------------------
    def reset(self) -> None:
        """Back to t = 0: rest positions, the initial velocities, handles at rest, no grabs."""
        self.state = self.model.state(velocities=self._initial_velocity)
        self._spare = self.model.state()
        self.control = self.model.control()
        self.frame, self.time = 0, 0.0
        for slot in range(len(self._grabbed)):
            self._grabbed[slot] = False
            self._attach_weights[self.grab_slots.start + slot] = 0.0
        self._grabs.clear()
        self._release_handles(0.0)
        self._push_weights()
        self._update_controls(0.0, 0.0)

    def positions(self) -> np.ndarray:
        """Current positions of every particle (N×3, m, float64)."""
        return self.state.positions()

    def tune(self) -> tuple[float, float]:
        """Fix the solver's (ρ, γ) for the whole run: tuned once here when "auto" (a few seconds on
        a CPU), so that later weight changes (grabs, released handles) never re-tune."""
        if self.parameters is None:
            rho, gamma = self.solver.parameters(self.dt)
            self.set_parameters(rho, gamma)
        return self.parameters

    def set_parameters(self, rho: float, gamma: float) -> None:
        """Use exactly these (ρ, γ) from now on (a checkpoint's, or tuned ones)."""
        self.parameters = (float(rho), float(gamma))
        self.solver.set_parameters(rho=float(rho), gamma=float(gamma))

    # -- controls -------------------------------------------------------------------------
    def _release_handles(self, t: float) -> bool:
        """Zero the weights of handles released before ``t``; True when any weight changed."""
        changed = False
        for h in self.handles:
            release = h["spec"].release
            weight = 0.0 if release is not None and t > release else h["spec"].weight
            sl = slice(h["slots"].start, h["slots"].stop)
            if np.any(self._attach_weights[sl] != weight):
                self._attach_weights[sl] = weight
                changed = True
        return changed

    def _push_weights(self) -> None:
        if len(self._attach_weights):
            self.model.set_attachments(self._attach_vertices, self._attach_weights)

    @staticmethod
    def _handle_targets(handle: dict, t: float) -> np.ndarray:
        """A handle's vertex targets (m) at time ``t`` (s): its region moved rigidly by its keys."""
        move, turn = motion_at(handle["spec"].keys, t)
        return (handle["rest"] - handle["centroid"]) @ rotation_matrix(turn).T + handle["centroid"] + move

    def _update_controls(self, t_start: float, t_end: float) -> None:
        """Handles, point grabs and moving colliders at ``t_end`` (the end of the coming step, s)."""
        for h in self.handles:
            self._attach_targets[h["slots"].start: h["slots"].stop] = self._handle_targets(h, t_end)
        self._place_turning_grabs()
        if len(self._attach_targets):
            self.control.set_attachment_targets(self._attach_targets)
        for index, c in enumerate(self.colliders):
            if getattr(c, "keys", None):
                start, _ = motion_at(c.keys, t_start)
                move, turn = motion_at(c.keys, t_end)
                rotation = rotation_matrix(turn) @ rotation_matrix(c.rotate_deg)
                velocity = (move - start) / max(t_end - t_start, 1e-300)
                self.model.set_collider_pose(index, np.asarray(c.center) + move, rotation, velocity)

    # -- stepping -------------------------------------------------------------------------
    def step_frame(self) -> list[StepStats]:
        """Advance one frame (``substeps`` PD steps). Raises StepFailed when a step fails; the
        state is then the last good step's."""
        self.tune()
        stats = []
        for k in range(self.substeps):
            index = self.frame * self.substeps + k
            t_start, t_end = index * self.dt, (index + 1) * self.dt
            if self._release_handles(t_end):
                self._push_weights()
            self._update_controls(t_start, t_end)
            s = self.solver.step(self.state, self._spare, self.control, self.dt)
            stats.append(s)
            if s.failed:
                raise StepFailed(self.frame + 1, k, s.reason or "no reason given")
            self.state, self._spare = self._spare, self.state
        self.frame += 1
        self.time = self.frame / self.fps
        return stats

    # -- grabbing -------------------------------------------------------------------------
    def _take_slots(self, count: int) -> list[int]:
        free = [s for s, used in enumerate(self._grabbed) if not used]
        if not free:
            raise FrepdInputError(f"all {len(self._grabbed)} grab slots are in use; release one first")
        if len(free) < count:
            raise FrepdInputError(f"{len(free)} of {len(self._grabbed)} grab slots are free and this grab needs "
                                  f"{count}; release a grab first")
        return free[:count]

    def _hold(self, vertices, weights, offsets: np.ndarray, target, triangle: np.ndarray | None,
              point=None) -> int:
        """Attach ``vertices`` with ``weights`` (N/m) to ``target`` (3,) m plus their ``offsets``
        (k×3, in the frame of ``triangle``'s current positions, or in world axes when None);
        returns the grab's slot."""
        slots = self._take_slots(len(vertices))
        grab = _Grab(slots, np.asarray(vertices, np.int64), np.asarray(offsets, float), triangle, point)
        for slot, vertex, weight in zip(slots, grab.vertices, weights, strict=True):
            self._grabbed[slot] = True
            self._attach_vertices[self.grab_slots.start + slot] = int(vertex)
            self._attach_weights[self.grab_slots.start + slot] = float(weight)
        self._grabs[slots[0]] = grab
        self._push_weights()
        self.move_grab(slots[0], target)
        return slots[0]

    @staticmethod
    def _grab_weight(stiffness: float | None) -> float:
        weight = DEFAULT_GRAB_STIFFNESS if stiffness is None else float(stiffness)
        if not np.isfinite(weight) or weight <= 0:
            raise FrepdInputError(f"grab: stiffness must be a positive number (N/m), got {stiffness!r}")
        return weight

    def grab(self, vertex: int, target, stiffness: float | None = None) -> int:
        """Attach particle ``vertex`` to ``target`` (3,) m with ``stiffness`` N/m; returns the slot."""
        if not 0 <= int(vertex) < self.model.particle_count:
            raise FrepdInputError(f"grab: vertex {vertex} does not exist (0..{self.model.particle_count - 1})")
        return self._hold([int(vertex)], [self._grab_weight(stiffness)], np.zeros((1, 3)), target, None)

    def grab_point(self, point, target, stiffness: float | None = None,
                   patch: tuple[int, int] | None = None) -> int:
        """Attach the material point at ``point`` (3,) m of the current surface to ``target`` (3,) m
        with ``stiffness`` N/m, through its patch's base triangle: each of the triangle's three
        vertices is held at the target plus its offset from the point, with the point's barycentric
        share of the stiffness, and the offsets turn with the triangle's frame; so the pull acts at
        the point and moves it to the target while the triangle may turn. ``patch`` is
        (object index, patch index); None: the patch whose deformed base triangle is nearest to
        ``point``. Returns the grab's slot (it uses three grab slots); :meth:`grab_position` gives
        the point's position."""
        y = np.asarray(point, float).reshape(3)
        q = self.positions()
        if patch is None:
            patch = self._nearest_patch(y, q)
        o, p = int(patch[0]), int(patch[1])
        if not (0 <= o < len(self.objects) and 0 <= p < self.objects[o].patch_count):
            raise FrepdInputError(f"grab_point: patch {patch} does not exist")
        triangle = self.objects[o].triangles[p] + self.object_ranges[o].start
        share = np.clip(_barycentric(y, q[triangle]), 0.0, None)  # a point off the triangle: its nearest side
        weights = self._grab_weight(stiffness) * share / share.sum()
        frame = _triangle_frame(q[triangle])
        rest = self._rest_point(o, p, y, q)
        return self._hold(triangle, weights, (q[triangle] - y) @ frame, target, triangle, (o, p, rest))

    def _nearest_patch(self, y: np.ndarray, q: np.ndarray) -> tuple[int, int]:
        best = (np.inf, (0, 0))
        for o, (obj, r) in enumerate(zip(self.objects, self.object_ranges, strict=True)):
            corners = q[obj.triangles + r.start]  # P×3×3
            b = np.clip(_barycentric(y, corners), 0.0, None)
            nearest = np.einsum("pk,pkj->pj", b / b.sum(axis=1, keepdims=True), corners)
            distance = np.linalg.norm(nearest - y, axis=1)
            if distance.min() < best[0]:
                best = (float(distance.min()), (o, int(np.argmin(distance))))
        return best[1]

    def _field(self, o: int):
        from frepd.geometry.field import PatchField

        if o not in self._fields:
            self._fields[o] = PatchField(self.objects[o], self.device, "float64")
        return self._fields[o]

    def _frame_of(self, o: int, p: int, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x₁, G) of patch ``p`` of object ``o``: Φ_p(X) = x₁ + G (X - X₁) at positions ``q``."""
        field = self._field(o)
        r = self.object_ranges[o]
        field.update_frames(q[r.start:r.stop])
        origin, gradient = field.frames()
        return origin[p], gradient[p]

    def _rest_point(self, o: int, p: int, y: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Rest-space point X of patch ``p`` with Φ_p(X) = ``y`` at positions ``q``."""
        origin, gradient = self._frame_of(o, p, q)
        X1 = self.objects[o].vertices[self.objects[o].triangles[p, 0]]
        return X1 + np.linalg.solve(gradient, y - origin)

    def held_grabs(self) -> list[int]:
        """Slots of the grabs held now."""
        return list(self._grabs)

    def grab_position(self, slot: int) -> np.ndarray:
        """Where the grabbed vertex or material point is now (3,) m."""
        grab = self._grab(slot)
        q = self.positions()
        if grab.point is None:
            return q[grab.vertices[0]]
        o, p, rest = grab.point
        origin, gradient = self._frame_of(o, p, q)
        return origin + gradient @ (rest - self.objects[o].vertices[self.objects[o].triangles[p, 0]])

    def _grab(self, slot: int) -> _Grab:
        if slot not in self._grabs:
            raise FrepdInputError(f"grab slot {slot} is not in use")
        return self._grabs[slot]

    def _place_grab(self, grab: _Grab, q: np.ndarray | None) -> None:
        """Targets of a grab's vertices: its target plus the offsets in the triangle's frame now."""
        frame = np.eye(3) if grab.triangle is None else _triangle_frame(q[grab.triangle])
        for slot, offset in zip(grab.slots, grab.offsets, strict=True):
            self._attach_targets[self.grab_slots.start + slot] = grab.target + frame @ offset

    def _place_turning_grabs(self) -> None:
        """Turn the offsets of point grabs with their triangles (before each step)."""
        turning = [g for g in self._grabs.values() if g.triangle is not None]
        if turning:
            q = self.positions()
            for grab in turning:
                self._place_grab(grab, q)

    def move_grab(self, slot: int, target) -> None:
        """Move the target (3,) m of a grab."""
        grab = self._grab(slot)
        grab.target = np.asarray(target, dtype=float).reshape(3)
        self._place_grab(grab, None if grab.triangle is None else self.positions())
        self.control.set_attachment_targets(self._attach_targets)

    def release(self, slot: int) -> None:
        """Let go of a grab."""
        grab = self._grabs.pop(self._grab(slot).slots[0])
        for s in grab.slots:
            self._grabbed[s] = False
            self._attach_weights[self.grab_slots.start + s] = 0.0
        self._push_weights()

    def nearest_surface_vertex(self, point) -> int:
        """The surface particle (global index) nearest to ``point`` (3,) m at the current positions."""
        surface = np.unique(self.model.surface_triangles)
        q = self.positions()[surface]
        return int(surface[np.argmin(np.linalg.norm(q - np.asarray(point, float), axis=1))])

    # -- checkpoints ----------------------------------------------------------------------
    def checkpoint(self) -> dict[str, np.ndarray]:
        """Everything that determines the future: positions, velocities (raw device precision,
        user's vertex order, like everything else in it), frame, (ρ, γ), attachment vertices,
        weights and targets."""
        rho, gamma = self.tune()
        rank = self.model.vertex_rank
        return {"q": self.state.q.numpy()[rank], "v": self.state.v.numpy()[rank], "frame": np.int64(self.frame),
                "rho": np.float64(rho), "gamma": np.float64(gamma),
                "attach_vertices": self._attach_vertices.copy(), "attach_weights": self._attach_weights.copy(),
                "attach_targets": self._attach_targets.copy(), "grabbed": np.asarray(self._grabbed, bool)}

    def restore(self, data) -> None:
        """Continue from a :meth:`checkpoint` of the same scene."""
        q, v = np.asarray(data["q"]), np.asarray(data["v"])
        if q.shape != (self.model.particle_count, 3):
            raise FrepdInputError(f"the checkpoint holds {len(q)} particles, the scene has "
                                  f"{self.model.particle_count}; it belongs to another scene")
        self.state = self.model.state(q, v)
        self.frame = int(data["frame"])
        self.time = self.frame / self.fps
        self._attach_vertices[:] = data["attach_vertices"]
        self._attach_weights[:] = data["attach_weights"]
        self._attach_targets[:] = data["attach_targets"]
        self._grabbed = [bool(g) for g in data["grabbed"]]
        # each held slot comes back as a vertex grab at its stored target (a point grab's turning
        # offsets are not checkpointed: its three vertices stay held where they were)
        self._grabs = {s: _Grab([s], self._attach_vertices[self.grab_slots.start + s: self.grab_slots.start + s + 1],
                                np.zeros((1, 3)), None, None, self._attach_targets[self.grab_slots.start + s].copy())
                       for s, used in enumerate(self._grabbed) if used}
        self._push_weights()
        self.control.set_attachment_targets(self._attach_targets)
        self.set_parameters(float(data["rho"]), float(data["gamma"]))
