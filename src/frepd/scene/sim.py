"""SceneSim: a validated scene turned into a model, a solver and a state that advance frame by
frame, with handles and moving colliders following their keys, and grab slots for viewers."""

from __future__ import annotations

import numpy as np

from frepd.errors import FrepdInputError
from frepd.scene.build import build_scene
from frepd.scene.drawing import scene_camera
from frepd.scene.grabs import Attachments, Grabs
from frepd.scene.motion import collider_motion
from frepd.scene.schema import Scene
from frepd.solvers.pd import PDSolver, StepStats


class StepFailed(RuntimeError):  # noqa: N818 (the interface's name)
    """A PD step reported failure: ``frame`` (the frame being computed), ``step`` (0-based
    substep of it) and the solver's ``reason``."""

    def __init__(self, frame: int, step: int, reason: str):
        super().__init__(f"the solver failed at frame {frame}, step {step}: {reason}")
        self.frame, self.step, self.reason = frame, step, reason


class SceneSim:
    """A scene, simulated. Attributes: ``model``, ``solver``, ``state``, ``control``, ``objects``
    (world-space PatchObjects), ``object_ranges`` (particle range per object), ``handles``
    (:class:`~frepd.scene.handles.Handle`), ``time`` (s), ``frame``, ``dt`` (s per PD step),
    ``camera``, ``ground`` (height of a ground plane, or None), ``attachments``
    (:class:`~frepd.scene.grabs.Attachments`, the host copy of the soft attachments) and
    ``grabs`` (:class:`~frepd.scene.grabs.Grabs`). The attachment slots ``grab_slots`` (a range)
    are reserved for :meth:`grab` and :meth:`grab_point`."""

    def __init__(self, scene: Scene, device: str | None = None, grab_slots: int = 0):
        self.scene = scene
        sim = scene.simulation
        self.device = device or ("cpu" if sim.device == "auto" else sim.device)
        self.fps, self.substeps, self.dt = sim.fps, sim.substeps, sim.step_dt
        built = build_scene(scene, self.device, grab_slots)
        self.model, self.objects, self.object_ranges = built.model, built.objects, built.object_ranges
        self.handles, self.grab_slots, self.ground = built.handles, built.grab_slots, built.ground
        self.colliders = scene.colliders
        self.solver = self._make_solver()
        self.attachments = Attachments(self.model)
        for h in self.handles:
            self.attachments.targets[h.slots.start: h.slots.stop] = h.rest
        self.grabs = Grabs(self.attachments, self.grab_slots, self.objects, self.object_ranges, self.device,
                           self.positions)
        self._initial_velocity = built.initial_velocity
        self.parameters: tuple[float, float] | None = None
        self.camera = scene_camera(scene, self.objects, self.handles, self.ground)
        self.reset()

    def _make_solver(self) -> PDSolver:
        return PDSolver(self.model, self.scene.solver.options())

    # -- state ----------------------------------------------------------------------------
    def reset(self) -> None:
        """Back to t = 0: rest positions, the initial velocities, handles at rest, no grabs."""
        self.state = self.model.state(velocities=self._initial_velocity)
        self._spare = self.model.state()
        self.control = self.model.control()
        self.frame, self.time = 0, 0.0
        self.grabs.clear()
        self._release_handles(0.0)
        self.attachments.push_weights()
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
        weights = self.attachments.weights
        for h in self.handles:
            weight, part = h.weight(t), slice(h.slots.start, h.slots.stop)
            if np.any(weights[part] != weight):
                weights[part] = weight
                changed = True
        return changed

    def _push_targets(self) -> None:
        self.control.set_attachment_targets(self.attachments.targets)

    def _update_controls(self, t_start: float, t_end: float) -> None:
        """Handles, point grabs and moving colliders at ``t_end`` (the end of the coming step, s)."""
        targets = self.attachments.targets
        for h in self.handles:
            targets[h.slots.start: h.slots.stop] = h.targets(t_end)
        self.grabs.place_turning()
        if len(targets):
            self._push_targets()
        for index, c in enumerate(self.colliders):
            if getattr(c, "keys", None):
                rotation, center, velocity = collider_motion(c, t_start, t_end)
                self.model.set_collider_pose(index, center, rotation, velocity)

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
                self.attachments.push_weights()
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
    def grab(self, vertex: int, target, stiffness: float | None = None) -> int:
        """Attach particle ``vertex`` to ``target`` (3,) m with ``stiffness`` N/m; returns the slot."""
        slot = self.grabs.grab_vertex(vertex, target, stiffness, self.model.particle_count)
        self._push_targets()
        return slot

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
        slot = self.grabs.grab_point(point, target, stiffness, patch)
        self._push_targets()
        return slot

    def held_grabs(self) -> list[int]:
        """Slots of the grabs held now."""
        return list(self.grabs.held)

    def grab_position(self, slot: int) -> np.ndarray:
        """Where the grabbed vertex or material point is now (3,) m."""
        return self.grabs.position(slot)

    def move_grab(self, slot: int, target) -> None:
        """Move the target (3,) m of a grab."""
        self.grabs.move(slot, target)
        self._push_targets()

    def release(self, slot: int) -> None:
        """Let go of a grab."""
        self.grabs.release(slot)

    def nearest_surface_vertex(self, point) -> int:
        """The surface particle (global index) nearest to ``point`` (3,) m at the current positions."""
        surface = np.unique(self.model.surface_triangles)
        q = self.positions()[surface]
        return int(surface[np.argmin(np.linalg.norm(q - np.asarray(point, float), axis=1))])

    # -- checkpoints ----------------------------------------------------------------------
    def checkpoint(self) -> dict[str, np.ndarray]:
        """Everything that determines the future: positions (absolute, float64: exact), velocities
        (raw device precision), both in the user's vertex order like everything else in it, frame,
        (ρ, γ), attachment vertices, weights and targets."""
        rho, gamma = self.tune()
        rank, a = self.model.vertex_rank, self.attachments
        return {"q": self.state.positions(), "v": self.state.v.numpy()[rank], "frame": np.int64(self.frame),
                "rho": np.float64(rho), "gamma": np.float64(gamma),
                "attach_vertices": a.vertices.copy(), "attach_weights": a.weights.copy(),
                "attach_targets": a.targets.copy(), "grabbed": np.asarray(self.grabs.used, bool)}

    def restore(self, data) -> None:
        """Continue from a :meth:`checkpoint` of the same scene."""
        q, v = np.asarray(data["q"]), np.asarray(data["v"])
        if q.shape != (self.model.particle_count, 3):
            raise FrepdInputError(f"the checkpoint holds {len(q)} particles, the scene has "
                                  f"{self.model.particle_count}; it belongs to another scene")
        self.state = self.model.state(q, v)
        self.frame = int(data["frame"])
        self.time = self.frame / self.fps
        a = self.attachments
        a.vertices[:] = data["attach_vertices"]
        a.weights[:] = data["attach_weights"]
        a.targets[:] = data["attach_targets"]
        self.grabs.restore(data["grabbed"])
        a.push_weights()
        self._push_targets()
        self.set_parameters(float(data["rho"]), float(data["gamma"]))
