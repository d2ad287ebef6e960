"""The browser viewer on viser: the live surface, colliders, pins and handles, grabbing by
click (a gizmo per grab) and by pointer drag, and live solver controls with a statistics overlay.

Threads: the simulation and tessellation threads of :mod:`frepd.viewer.loop`, viser's server
thread and callback pool, and one display thread that moves the latest meshes and markers to
the browser. None of them waits for the simulation: they read latest-frame slots and queue
commands."""

from __future__ import annotations

import contextlib
import io
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np
import viser
from viser._messages import RunJavascriptMessage

from frepd.errors import FrepdInputError
from frepd.viewer.colliders import add_collider_nodes, pose_collider_nodes
from frepd.viewer.controls import build_controls
from frepd.viewer.loop import SimulationLoop, SurfaceMesher, start_tessellation
from frepd.viewer.normals import EXACT_NORMALS_JS, normals_node, surface_node
from frepd.viewer.picking import first_hit

SURFACE_COLOR = (214, 160, 110)
PIN_COLOR = (220, 40, 40)
HANDLE_COLOR = (250, 200, 30)
DISPLAY_HZ = 30.0  # default of the most mesh updates a second that go to the browser
OVERLAY_HZ = 4.0


@dataclass
class Grab:
    """A grab made in the viewer: its slot, the surface point (3,) m it took hold of, and its
    gizmo (None for a pointer drag, which ends at release)."""

    slot: int
    point: np.ndarray
    gizmo: viser.TransformControlsHandle | None = None
    button: viser.GuiButtonHandle | None = None


def check_host(host: str) -> None:
    """Raise FrepdInputError unless this machine can listen on ``host`` (viser would retry port
    after port for ever on an address that is not its own)."""
    try:
        family = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)[0][0]
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.bind((host, 0))
    except OSError as exc:
        raise FrepdInputError(f"--host {host}: cannot listen on this address ({exc.strerror or exc}); use 127.0.0.1, "
                              "0.0.0.0 or an address of this machine") from None


class Viewer:
    """Serves ``sim`` (the :class:`frepd.scene.SceneSim` interface, built with grab slots) at
    http://host:port. ``level`` is the initial tessellation level, ``realtime`` paces the
    simulation to simulated time. :meth:`start` returns at once; :meth:`stop` ends every thread."""

    def __init__(self, sim, *, host: str = "127.0.0.1", port: int = 8080, level: int = 6,
                 realtime: bool = True, device: str = "cpu"):
        self.sim = sim
        self.loop = SimulationLoop(sim, realtime=realtime)
        self.mesher = SurfaceMesher(sim.objects, sim.object_ranges, self.loop.frames, level, device)
        self.grabs: dict[int, Grab] = {}
        self.drags: dict[int, Grab] = {}  # client id -> the grab its pointer drag holds
        self._grabs_lock = threading.Lock()
        self.display_hz = DISPLAY_HZ
        self._stop = threading.Event()
        self._display_thread: threading.Thread | None = None
        self._last_mesh: tuple[np.ndarray, np.ndarray] | None = None  # for picking (world space)
        self._shown_layout = (np.zeros(1, np.int64), 1)  # (first face of each object in _last_mesh, level)
        self._status = ""
        check_host(host)
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints its own banner; the CLI prints the URL
            self.server = viser.ViserServer(host=host, port=port, label="frepd", verbose=False)
        self.server.scene.set_up_direction("+y")
        self._surfaces: list[viser.MeshHandle] = []
        self._normal_nodes: list[viser.PointCloudHandle] = []  # exact normals for the browser (frepd.viewer.normals)
        self._surface_level: int | None = None
        self._collider_nodes: list = []
        self._markers: dict = {}
        self.shown_frame = -1  # number of the simulated frame last sent to the browser
        self.controls = build_controls(self)  # by name, for scripts and tests

    @property
    def url(self) -> str:
        """The address the viewer serves at."""
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> None:
        """Start simulating, tessellating and serving; returns once the first mesh is shown."""
        frame = self.loop.frames.get()[1]
        if frame is None:
            self.loop.publish()
            frame = self.loop.frames.get()[1]
        self._add_colliders()
        self._frame_camera(frame.positions)
        # once: every client, present and future, runs it (viser replays it to each new page)
        self.server.scene._websock_interface.queue_message(RunJavascriptMessage(source=EXACT_NORMALS_JS))
        self._show(self.mesher.tessellate(frame), frame)
        start_tessellation(self.loop, self.mesher)
        self.loop.start()
        self._display_thread = threading.Thread(target=self._display, name="frepd-display", daemon=True)
        self._display_thread.start()

    def stop(self) -> None:
        """Stop the display, tessellation and simulation threads and the server."""
        self._stop.set()
        if self._display_thread is not None:
            self._display_thread.join(10.0)
        self.mesher.stop()
        self.loop.stop()
        with contextlib.redirect_stdout(io.StringIO()):  # viser's "Server stopped" line
            self.server.stop()

    def positions(self) -> np.ndarray:
        """Particle positions (N×3, m) of the latest simulated frame."""
        return self.loop.frames.get()[1].positions

    def active_grabs(self) -> dict[int, np.ndarray]:
        """Slot -> where its grabbed point is in the latest simulated frame (3,) m, for every grab
        held now (gizmo grabs and pointer drags)."""
        frame = self.loop.frames.get()[1]
        with self._grabs_lock:
            slots = [g.slot for g in [*self.grabs.values(), *self.drags.values()]]
        return {s: frame.grab_positions[s] for s in slots if s in frame.grab_positions}

    # -- scene ----------------------------------------------------------------------------
    def _frame_camera(self, q: np.ndarray) -> None:
        """The scene's camera when the simulation has one (``sim.camera``, a frepd Camera), else a
        view of the positions ``q`` from above and in front."""
        camera = getattr(self.sim, "camera", None)
        initial = self.server.initial_camera
        if camera is not None:
            initial.position, initial.look_at, initial.up = camera.eye, camera.target, camera.up
            initial.fov = np.radians(camera.fov)
            return
        lo, hi = q.min(axis=0), q.max(axis=0)
        center, size = 0.5 * (lo + hi), float(np.linalg.norm(hi - lo))
        initial.look_at = tuple(center)
        initial.position = tuple(center + size * np.array([0.35, 0.75, 0.9]))
        initial.up = (0.0, 1.0, 0.0)

    def _add_colliders(self) -> None:
        """One node per collider of the model, in the model's order, posed from each frame."""
        self._collider_nodes = add_collider_nodes(self.server.scene, self.sim.model, self.sim.positions())

    def _show(self, surface, frame) -> None:
        """Send a tessellated frame and its markers to the browser (display thread)."""
        scene = self.server.scene
        V_all, F_all, offset = [], [], 0
        rebuild = surface.level != self._surface_level
        with self.server.atomic():
            for i, (V, F, N) in enumerate(surface.meshes):
                normals = N.astype(np.float32)
                if rebuild:
                    if len(self._surfaces) > i:
                        self._surfaces[i].remove()
                        self._normal_nodes[i].remove()
                    handle = scene.add_mesh_simple(surface_node(i), V, F, color=SURFACE_COLOR, side="double")
                    normal_node = scene.add_point_cloud(normals_node(i), normals, colors=SURFACE_COLOR,
                                                        point_size=0.0, precision="float32", visible=False)
                    self._wire_surface(handle)
                    if len(self._surfaces) > i:
                        self._surfaces[i], self._normal_nodes[i] = handle, normal_node
                    else:
                        self._surfaces.append(handle)
                        self._normal_nodes.append(normal_node)
                else:
                    self._surfaces[i].vertices = V
                    self._normal_nodes[i].points = normals
                V_all.append(V)
                F_all.append(F + offset)
                offset += len(V)
            self._surface_level = surface.level
            self._last_mesh = (np.concatenate(V_all), np.concatenate(F_all))
            self._shown_layout = (np.cumsum([0] + [len(F) for _V, F, _N in surface.meshes]), surface.level)
            size = float(np.linalg.norm(np.ptp(self._last_mesh[0], axis=0)))
            self._marker("/pins", frame.pins, PIN_COLOR, 0.012 * size)
            self._marker("/handles", frame.attachment_targets, HANDLE_COLOR, 0.012 * size)
            self._marker("/handle_lines", np.stack([frame.attached, frame.attachment_targets], axis=1),
                         HANDLE_COLOR, 0.003 * size)
            pose_collider_nodes(self._collider_nodes, frame.collider_positions, frame.collider_rotations)
        self.shown_frame = surface.frame

    def _marker(self, name: str, points: np.ndarray, color, size: float) -> None:
        """Points (K×3) or line segments (K×2×3) named ``name``: made once, then moved; hidden when K = 0."""
        node = self._markers.get(name)
        if not len(points):
            if node is not None:
                node.visible = False
            return
        points = points.astype(np.float32)
        if node is None or node.points.shape != points.shape:
            if node is not None:
                node.remove()
            if points.ndim == 3:
                node = self.server.scene.add_line_segments(name, points, colors=color, thickness=size)
            else:
                node = self.server.scene.add_point_cloud(name, points, colors=color, point_size=size,
                                                         point_shape="circle")
            self._markers[name] = node
        else:
            node.points = points
            node.visible = True

    def _display(self) -> None:
        seen, last_overlay = 0, 0.0
        while not self._stop.is_set():
            version, surface = self.mesher.meshes.wait_newer(seen, 0.1)
            now = time.perf_counter()
            if now - last_overlay > 1.0 / OVERLAY_HZ:
                self._update_overlay()
                last_overlay = now
            if version == seen or surface is None:
                continue
            seen = version
            try:
                self._show(surface, self.loop.frames.get()[1])
            except Exception as exc:  # keep the page live and say what went wrong
                self._status = f"display update failed: {exc}"
            self._stop.wait(max(1.0 / self.display_hz - (time.perf_counter() - now), 0.0))

    # -- grabbing -------------------------------------------------------------------------
    def _grab_stiffness(self) -> float | None:
        value = float(self._gui_grab_stiffness.value)
        return value if value > 0 else None

    def _wire_surface(self, handle: viser.MeshHandle) -> None:
        handle.on_click(self._on_surface_click)
        handle.on_drag("left")(self._on_surface_drag)

    def _surface_patch(self, point: np.ndarray, face: int | None = None) -> tuple[int, int]:
        """(object, patch) of ``face`` of the shown mesh, or of its face nearest to ``point``."""
        V, F = self._last_mesh
        offsets, level = self._shown_layout
        if face is None:
            face = int(np.argmin(np.linalg.norm(V[F].mean(axis=1) - point, axis=1)))
        obj = int(np.searchsorted(offsets, face, side="right")) - 1
        return obj, int(face - offsets[obj]) // (level * level)  # a level-L surface has L² faces per patch

    def _grab_point(self, point: np.ndarray, patch: tuple[int, int]) -> int:
        """Queue a grab of the surface ``point`` of ``patch`` held where it is, and a frame that
        shows it (also while paused); returns the slot (waits for the simulation thread)."""
        stiffness = self._grab_stiffness()

        def grab() -> int:
            slot = self.sim.grab_point(point, point, stiffness, patch)
            self.loop.publish()
            return slot
        return self.loop.call(grab).result(timeout=30.0)

    def _on_surface_click(self, event) -> None:
        """A click on the surface: grab the point under the pointer and give it a gizmo."""
        if self._last_mesh is None:
            return
        hit = first_hit(event.ray_origin, event.ray_direction, *self._last_mesh)
        if hit is None:
            return
        point, face = hit
        try:
            slot = self._grab_point(point, self._surface_patch(point, face))
        except Exception as exc:
            self._status = f"grab failed: {exc}"
            return
        scale = 0.15 * float(np.linalg.norm(np.ptp(self._last_mesh[0], axis=0)))
        gizmo = self.server.scene.add_transform_controls(f"/grabs/{slot}", scale=scale, position=point,
                                                         disable_rotations=True, depth_test=False)
        button = self._gui_grab_folder_button(slot)
        with self._grabs_lock:
            self.grabs[slot] = Grab(slot, point, gizmo, button)

        @gizmo.on_update
        def _(_event) -> None:
            target = np.asarray(gizmo.position, np.float64)
            self.loop.call(lambda: self.sim.move_grab(slot, target))

    def _gui_grab_folder_button(self, slot: int) -> viser.GuiButtonHandle:
        with self._grab_folder:
            button = self.server.gui.add_button(f"Release grab {slot}")
        button.on_click(lambda _event: self.release(slot))
        return button

    def release(self, slot: int) -> None:
        """Release the gizmo grab in ``slot``."""
        with self._grabs_lock:
            grab = self.grabs.pop(slot, None)
        if grab is None:
            return
        self.loop.call(lambda: self.sim.release(slot))
        grab.gizmo.remove()
        grab.button.remove()

    def release_all(self) -> None:
        """Release every gizmo grab."""
        for slot in list(self.grabs):
            self.release(slot)

    async def _on_surface_drag(self, event) -> None:
        """A pointer drag on the surface: hold the surface point under the pointer at the pointer
        until release. Async, so the phases of one drag arrive in order; the work is queued,
        never awaited."""
        client = event.client_id
        if event.phase == "start":
            start = np.asarray(event.start_position, np.float64)
            stiffness = self._grab_stiffness()
            patch = self._surface_patch(start)

            def grab():
                slot = self.sim.grab_point(start, start, stiffness, patch)
                with self._grabs_lock:
                    self.drags[client] = Grab(slot, start)

            self.loop.call(grab)
        elif event.phase == "update":
            end = np.asarray(event.end_position, np.float64)

            def move():
                if client in self.drags:
                    self.sim.move_grab(self.drags[client].slot, end)

            self.loop.call(move)
        else:
            def release():
                with self._grabs_lock:
                    grab = self.drags.pop(client, None)
                if grab is not None:
                    self.sim.release(grab.slot)

            self.loop.call(release)

    # -- controls -------------------------------------------------------------------------
    def _report(self, future) -> None:
        """Show the error of a queued control change, if it raises, in the overlay."""
        def done(f):
            if f.exception() is not None:
                self._status = f"control change failed: {f.exception()}"
        future.add_done_callback(done)

    def _update_overlay(self) -> None:
        frame = self.loop.frames.get()[1]
        surface = self.mesher.meshes.get()[1]
        lines = [f"| | |\n|---|---|\n| simulation | {self.loop.rate():.1f} frames/s |"]
        if frame is not None and frame.stats:
            s = frame.stats[-1]
            ms_step = np.mean([x.total_ms for x in frame.stats])
            lines += [f"| ms per step | {ms_step:.1f} ({len(frame.stats)} per frame) |",
                      f"| iterations | {s.iterations} |", f"| gradient ratio | {s.gradient_ratio:.2e} |",
                      f"| guard restarts | {sum(x.restarts for x in frame.stats)} |",
                      f"| ρ / γ | {s.rho:.5f} / {s.gamma:.3f} |"]
        if surface is not None:
            vertices = sum(len(m[0]) for m in surface.meshes)
            lines.append(f"| tessellation | {self.mesher.rate():.1f} frames/s, {surface.tessellation_ms:.1f} ms, "
                         f"L = {surface.level}, {vertices} vertices |")
        if frame is not None:
            lines.append(f"| frame / time | {frame.number} / {frame.time:.2f} s |")
        self._pause_button.label = "Resume" if self.loop.paused else "Pause"  # the loop pauses itself on errors
        state = "paused" if self.loop.paused else "running"
        if self.loop.error:
            state = f"stopped: {self.loop.error}"
        lines.append(f"| state | {state} |")
        if self._status:
            lines.append(f"| note | {self._status} |")
        self._overlay.content = "\n".join(lines)
