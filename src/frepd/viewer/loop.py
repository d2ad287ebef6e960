"""The viewer's two worker threads and what they hand over.

The simulation thread steps a :class:`frepd.scene.SceneSim` at its own rate and publishes every
frame into a lock-protected latest-frame slot. Everything that changes the simulation (grabs,
controls, reset) is queued as a command and run on that thread between frames, so the
simulation is never touched by two threads at once and the viewer never waits for it. The
tessellation thread takes the latest frame, tessellates every object at the level the user
picked (normals from the exact field) and publishes the meshes into a second slot; it holds the
solver's capture lock while it launches. Warp releases the GIL inside its kernels, so the two
threads use both CPU cores."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from frepd.geometry.field import PatchField
from frepd.geometry.tessellate import Tessellator
from frepd.solvers.pd.launches import CAPTURE_LOCK

# A moving average over this many seconds gives the rates shown in the overlay.
RATE_WINDOW_S = 1.0


class LatestSlot:
    """Holds the latest value put into it, with a version that counts the puts; readers never
    see a half-written value and never block the writer for longer than a reference swap."""

    def __init__(self, value=None):
        self._cond = threading.Condition()
        self._value = value
        self._version = 0

    def put(self, value) -> None:
        """Store ``value`` as the newest one and wake the threads waiting for it."""
        with self._cond:
            self._value = value
            self._version += 1
            self._cond.notify_all()

    def get(self) -> tuple[int, object]:
        """(version, value)."""
        with self._cond:
            return self._version, self._value

    def wait_newer(self, version: int, timeout: float) -> tuple[int, object]:
        """(version, value) once the version exceeds ``version``, or the current pair after
        ``timeout`` seconds."""
        with self._cond:
            self._cond.wait_for(lambda: self._version > version, timeout)
            return self._version, self._value


class RateMeter:
    """Events per second over the last :data:`RATE_WINDOW_S` seconds."""

    def __init__(self):
        self._times: list[float] = []

    def tick(self, now: float) -> None:
        """Count an event at time ``now`` (s, perf_counter)."""
        self._times.append(now)
        while self._times and self._times[0] < now - RATE_WINDOW_S:
            self._times.pop(0)

    def rate(self, now: float) -> float:
        """Events per second over the last RATE_WINDOW_S seconds before ``now`` (0 with fewer than two)."""
        recent = [t for t in self._times if t >= now - RATE_WINDOW_S]
        if len(recent) < 2:
            return 0.0
        return (len(recent) - 1) / max(recent[-1] - recent[0], 1e-9)


@dataclass
class SimFrame:
    """One simulated frame: ``positions`` (N×3, m) after it, the frame's step statistics
    (``frepd.solvers.pd.StepStats``), its wall and CPU time ``sim_ms``, ``sim_cpu_ms``, the pinned positions (P×3), the
    active soft attachments (vertex positions A×3 and targets A×3, m) and the collider poses
    (positions C×3, rotations C×3×3), and where each grab's grabbed point is."""

    number: int
    time: float
    positions: np.ndarray
    stats: list = field(default_factory=list)
    sim_ms: float = 0.0
    sim_cpu_ms: float = 0.0  # CPU time of the simulation thread for the frame (what it costs an idle core)
    pins: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    attached: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    attachment_targets: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    collider_positions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    collider_rotations: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    grab_positions: dict[int, np.ndarray] = field(default_factory=dict)  # grab slot -> its grabbed point (3,) m


def capture_frame(sim, number: int, stats: list, sim_ms: float, sim_cpu_ms: float = 0.0) -> SimFrame:
    """A :class:`SimFrame` of ``sim``'s current state (call on the simulation thread)."""
    model = sim.model
    q = sim.positions()
    attached = targets = np.zeros((0, 3))
    group = model.group("attachment")
    if group is not None:
        active = group.weights > 0
        attached = q[model.attachment_vertices[active]]
        targets = sim.control.attachment_targets.numpy().astype(np.float64).reshape(-1, 3)[active] + model.origin
    return SimFrame(
        number=number, time=float(sim.time), positions=q, stats=stats, sim_ms=sim_ms, sim_cpu_ms=sim_cpu_ms,
        pins=q[model.pinned_mask], attached=attached, attachment_targets=targets,
        collider_positions=model.collider_positions.numpy().astype(np.float64).reshape(-1, 3) + model.origin,
        collider_rotations=model.collider_rotations.numpy().astype(np.float64).reshape(-1, 3, 3),
        grab_positions={slot: sim.grab_position(slot) for slot in sim.held_grabs()},
    )


class SimulationLoop:
    """Runs ``sim`` on its own thread. ``realtime`` paces frames to the simulated time (one
    frame per frame duration); off, it steps as fast as it can. Commands submitted with
    :meth:`call` run on the thread before the next frame, in order."""

    def __init__(self, sim, realtime: bool = True, paused: bool = False):
        self.sim = sim
        self.realtime = realtime
        self.paused = paused
        self.frames = LatestSlot()
        self.error: str | None = None  # why the simulation stopped itself, one sentence
        self._commands: list[tuple[Callable, Future]] = []
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._steps_requested = 0
        self._rate = RateMeter()
        self._thread: threading.Thread | None = None
        self.on_frame: Callable[[SimFrame], None] | None = None  # runs on this thread after each publish

    # -- control from any thread ----------------------------------------------------------
    def call(self, action: Callable[[], object]) -> Future:
        """Run ``action()`` on the simulation thread before its next frame; the Future holds
        its result or exception."""
        future: Future = Future()
        with self._lock:
            self._commands.append((action, future))
        self._wake.set()
        if self._thread is None or not self._thread.is_alive():  # not started: run now
            self._drain()
        return future

    def step_once(self) -> None:
        """Advance one frame while paused."""
        with self._lock:
            self._steps_requested += 1
        self._wake.set()

    def set_paused(self, paused: bool) -> None:
        """Pause or resume the simulation thread (resuming clears the last error)."""
        self.paused = paused
        if not paused:
            self.error = None
        self._wake.set()

    def rate(self) -> float:
        """Simulated frames per second over the last second."""
        return self._rate.rate(time.perf_counter())

    def start(self) -> None:
        """Start the simulation thread."""
        self._thread = threading.Thread(target=self._run, name="frepd-simulation", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the thread after its current frame (waits at most ``timeout`` s)."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)

    # -- the thread -----------------------------------------------------------------------
    def _drain(self) -> None:
        with self._lock:
            commands, self._commands = self._commands, []
        for action, future in commands:
            if future.set_running_or_notify_cancel():
                try:
                    future.set_result(action())
                except Exception as exc:  # the viewer shows it; the simulation goes on
                    future.set_exception(exc)

    def publish(self, stats: list | None = None, sim_ms: float = 0.0, sim_cpu_ms: float = 0.0) -> None:
        """Put the simulation's current state into :attr:`frames` (simulation thread only)."""
        frame = capture_frame(self.sim, int(self.sim.frame), stats or [], sim_ms, sim_cpu_ms)
        self.frames.put(frame)
        if self.on_frame is not None:
            self.on_frame(frame)

    def _run(self) -> None:
        self.publish()
        while not self._stop.is_set():
            self._drain()
            with self._lock:
                stepping = self._steps_requested > 0
                self._steps_requested = max(self._steps_requested - 1, 0)
            if self.paused and not stepping:
                self._wake.wait(0.05)
                self._wake.clear()
                continue
            start, cpu_start, sim_time = time.perf_counter(), time.thread_time(), float(self.sim.time)
            try:
                stats = self.sim.step_frame()
            except Exception as exc:  # e.g. frepd.scene.StepFailed: pause and say why
                self.error = str(exc) or type(exc).__name__
                self.paused = True
                continue
            elapsed = time.perf_counter() - start
            self._rate.tick(time.perf_counter())
            self.publish(stats, 1e3 * elapsed, 1e3 * (time.thread_time() - cpu_start))
            if self.realtime:
                self._wake.wait(max(float(self.sim.time) - sim_time - elapsed, 0.0))
                self._wake.clear()


class LiveSurface:
    """A level-L tessellation of one patch object whose rest-space part is computed once.

    The surface height h and the gradient of F' at a sample depend on rest-space quantities
    only, so the rest samples X = P + h·n and their exact field normals n₀ ∝ -∇F'(X) come from
    one float64 :class:`Tessellator` run at rest (where every frame Φ is the identity). A frame
    then only maps them, with the tessellation kernel's own formulas x = Φ_p(X) = x₁ + G (X - X₁)
    and n ∝ G⁻ᵀ n₀: two sparse products (4 and 3 entries a row) with the patches' frames, in
    place of a root search per sample, and scipy runs them without holding the GIL, so the
    simulation thread keeps its core."""

    def __init__(self, obj, level: int, device: str = "cpu"):
        self.field = PatchField(obj, device, "float64")
        tessellator = Tessellator(self.field, level)  # checks the level
        self.level = level
        self.rest_vertices, self.faces, self.rest_normals = tessellator.mesh()
        self.sample_patch = tessellator.sample_patch.numpy().astype(np.int64)
        count, patches = len(self.sample_patch), obj.patch_count
        origin = obj.vertices[obj.triangles[self.sample_patch, 0]]
        offsets = np.concatenate([self.rest_vertices - origin, np.ones((count, 1))], axis=1)  # [X - X₁; 1]

        def per_patch(values: np.ndarray) -> sp.csr_matrix:
            """Row s holds ``values[s]`` in the columns of its patch's block (width k)."""
            k = values.shape[1]
            columns = (k * self.sample_patch[:, None] + np.arange(k)).ravel()
            return sp.csr_matrix((values.ravel(), (np.repeat(np.arange(count), k), columns)),
                                 shape=(count, k * patches))

        self._place = per_patch(offsets)  # times the stacked [G | x₁]ᵀ (4P×3): positions
        self._turn = per_patch(self.rest_normals)  # times the stacked G⁻¹ (3P×3): G⁻ᵀ n₀

    def mesh(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices V×3 m, faces F×3, unit normals V×3) of the surface at positions ``q`` (N×3 m
        of this object's vertices)."""
        self.field.update_frames(np.asarray(q, np.float64))
        origin, gradient = self.field.frames()
        affine = np.concatenate([gradient, origin[:, :, None]], axis=2)  # P×3×4
        vertices = self._place @ affine.transpose(0, 2, 1).reshape(-1, 3)
        normals = self._turn @ self.field.frame_inverse.numpy().reshape(-1, 3)  # row 3p+j: (G⁻¹)_j·
        normals /= np.sqrt(np.einsum("ij,ij->i", normals, normals))[:, None]
        return vertices, self.faces, normals


@dataclass
class SurfaceMesh:
    """Tessellated surfaces of one frame: per object (vertices V×3, faces F×3, normals V×3), and
    the wall and CPU time the tessellation took (ms)."""

    frame: int
    level: int
    meshes: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    tessellation_ms: float
    tessellation_cpu_ms: float = 0.0


class SurfaceMesher:
    """Tessellates the latest frame of ``frames`` on its own thread at :attr:`level`."""

    def __init__(self, objects, object_ranges, frames: LatestSlot, level: int, device: str = "cpu"):
        self.objects = list(objects)
        self.device = device
        self.ranges = [range(r.start, r.stop) for r in object_ranges]
        self.frames = frames
        self.meshes = LatestSlot()
        self.surfaces = [LiveSurface(obj, level, device) for obj in self.objects]
        self.level = level
        self._stop = threading.Event()
        self._rate = RateMeter()
        self._thread: threading.Thread | None = None

    def set_level(self, level: int) -> None:
        """Tessellate at ``level`` (1 to 64) from the next frame on: the surfaces are built here,
        then swapped in whole, so the thread never sees a mix of levels."""
        with CAPTURE_LOCK:  # the surfaces' arrays are not swept into a graph being captured
            self.surfaces = [LiveSurface(obj, int(level), self.device) for obj in self.objects]
        self.level = int(level)

    def rate(self) -> float:
        """Tessellated frames per second over the last second."""
        return self._rate.rate(time.perf_counter())

    def tessellate(self, frame: SimFrame) -> SurfaceMesh:
        """Meshes of every object at the frame's positions."""
        surfaces = self.surfaces
        start, cpu_start = time.perf_counter(), time.thread_time()
        with CAPTURE_LOCK:  # not swept into a graph the simulation thread is capturing
            meshes = [s.mesh(frame.positions[r]) for s, r in zip(surfaces, self.ranges, strict=True)]
        return SurfaceMesh(frame.number, surfaces[0].level, meshes, 1e3 * (time.perf_counter() - start),
                           1e3 * (time.thread_time() - cpu_start))

    def update(self, frame: SimFrame) -> None:
        """Tessellate ``frame`` on the calling thread and publish it (instead of :meth:`start`)."""
        self.meshes.put(self.tessellate(frame))
        self._rate.tick(time.perf_counter())

    def start(self) -> None:
        """Start the tessellation thread."""
        self._thread = threading.Thread(target=self._run, name="frepd-tessellation", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the thread after its current mesh (waits at most ``timeout`` s)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def _run(self) -> None:
        seen, level = 0, self.level
        while not self._stop.is_set():
            version, frame = self.frames.wait_newer(seen, 0.05)
            if frame is None or (version == seen and level == self.level):
                continue  # nothing new: no frame, and the level did not change
            seen, level = version, self.level
            self.update(frame)


def start_tessellation(loop: SimulationLoop, mesher: SurfaceMesher) -> None:
    """Tessellate every frame of ``loop``: on the mesher's own thread on a CPU; on the simulation
    thread on a GPU, where it is cheap (and Warp's current stream is per device, not per thread)."""
    if mesher.surfaces[0].field.device.is_cuda:
        loop.on_frame = mesher.update
    else:
        mesher.start()


def measure_rate(sim, level: int, seconds: float | None = None, device: str = "cpu",
                 frames: int | None = None) -> dict:
    """Run ``sim`` unpaced on the simulation thread with tessellation at ``level`` on its own
    thread for ``seconds`` or ``frames`` simulated frames, whichever ends first (after one
    warm-up frame); returns frames per second of both and their mean ms (simulation per frame
    and per step, tessellation per frame). Wall times include waiting for a busy core; the
    threads' CPU times do not: ``idle_rate_fps`` = 1000 / the larger CPU ms per frame."""
    loop = SimulationLoop(sim, realtime=False, paused=True)
    mesher = SurfaceMesher(sim.objects, sim.object_ranges, loop.frames, level, device)
    loop.publish(sim.step_frame())  # warm-up: kernels load, ρ/γ are tuned
    mesher.tessellate(loop.frames.get()[1])
    frames_before = loop.frames.get()[0]
    sim_ms, sim_cpu_ms, step_ms, tess_ms, tess_cpu_ms, iterations = [], [], [], [], [], []
    start_tessellation(loop, mesher)
    loop.start()
    start = time.perf_counter()
    loop.set_paused(False)
    seen_frame, seen_mesh = frames_before, 0
    seconds = float("inf") if seconds is None else seconds
    frames = frames or (1 << 62)
    while time.perf_counter() - start < seconds and seen_frame - frames_before < frames:
        version, frame = loop.frames.wait_newer(seen_frame, 0.1)
        if version > seen_frame and frame.stats:
            sim_ms.append(frame.sim_ms)
            sim_cpu_ms.append(frame.sim_cpu_ms)
            step_ms.extend(s.total_ms for s in frame.stats)
            iterations.extend(s.iterations for s in frame.stats)
        seen_frame = version
        mesh_version, mesh = mesher.meshes.get()
        if mesh_version > seen_mesh:
            tess_ms.append(mesh.tessellation_ms)
            tess_cpu_ms.append(mesh.tessellation_cpu_ms)
            seen_mesh = mesh_version
    elapsed = time.perf_counter() - start
    frames_done = loop.frames.get()[0] - frames_before
    meshes_done = mesher.meshes.get()[0]
    loop.stop()
    mesher.stop()
    vertices = sum(len(m[0]) for m in mesher.meshes.get()[1].meshes)
    mean = lambda values: float(np.mean(values)) if values else None  # noqa: E731
    cpu = [v for v in (mean(sim_cpu_ms), mean(tess_cpu_ms)) if v]
    return {
        "level": level, "seconds": elapsed, "vertices": vertices,
        "simulation_fps": frames_done / elapsed, "tessellation_fps": meshes_done / elapsed,
        "rate_fps": min(frames_done, meshes_done) / elapsed,
        "sim_ms_per_frame": mean(sim_ms), "sim_cpu_ms_per_frame": mean(sim_cpu_ms), "ms_per_step": mean(step_ms),
        "iterations_per_step": mean(iterations), "tessellation_ms": mean(tess_ms),
        "tessellation_cpu_ms": mean(tess_cpu_ms), "idle_rate_fps": 1e3 / max(cpu) if cpu else None,
        "load_average": os.getloadavg()[0],
    }
