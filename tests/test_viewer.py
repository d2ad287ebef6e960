"""The browser viewer in a real headless Chromium: the page draws the surface with the exact field
normals, a pointer drag and a click on it grab surface points in the server's simulation, the
server binds where it is told and leaves no thread behind; a grabbed patch point goes to its
target. Every wait is bounded, so a hung browser fails the test instead of
hanging the run."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import viser.transforms as vtf
from conftest import missing_extra

from frepd.errors import FrepdInputError
from frepd.geometry.field import PatchField
from frepd.geometry.tessellate import Tessellator
from frepd.scene import SceneSim, load_scene
from frepd.viewer import Viewer
from frepd.viewer.picking import ray_mesh_hit

pytestmark = pytest.mark.timeout(240)

CHROMIUM, CHROMEDRIVER = shutil.which("chromium"), shutil.which("chromedriver")
WINDOW = (1000, 700)


def frames_later(loop, count: int, timeout: float = 30.0):
    """(the latest simulated frame, the one ``count`` frames after it, or the latest within ``timeout`` s)."""
    version, first = loop.frames.get()
    frame, end = first, time.monotonic() + timeout
    while frame.number < first.number + count and time.monotonic() < end:
        version, frame = loop.frames.wait_newer(version, 1.0)
    return first, frame


def wait_for(condition, timeout: float, what: str, interval: float = 0.1):
    """condition()'s first truthy value within ``timeout`` s, else fail naming ``what``."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = condition()
        if value:
            return value
        time.sleep(interval)
    pytest.fail(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture(scope="module")
def sheet_scene(tmp_path_factory) -> Path:
    """A 0.6 m × 0.4 m free-form sheet (12×8 squares, a bump or dent per patch) hanging in the
    x-y plane from its top edge, well above the ground: it settles at once and stays until pulled."""
    folder = tmp_path_factory.mktemp("viewer_scene")
    nx, nz = 12, 8
    x, y = np.meshgrid(np.linspace(-0.3, 0.3, nx + 1), np.linspace(-0.2, 0.2, nz + 1), indexing="ij")
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    faces = []
    for i in range(nx):
        for k in range(nz):
            a, b, c, d = i * (nz + 1) + k, (i + 1) * (nz + 1) + k, (i + 1) * (nz + 1) + k + 1, i * (nz + 1) + k + 1
            faces += [(a, b, d), (b, c, d)]  # normals along +z
    lines = [f"v {p[0]} {p[1]} {p[2]}" for p in vertices] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    (folder / "sheet.obj").write_text("\n".join(lines) + "\n")
    (folder / "sheet.toml").write_text("""
[simulation]
fps = 30
substeps = 1
damping = 4.0

[solver]
method = "direct"  # steady at rest; the viewer, not the Chebyshev sequence, is under test here
iterations = 16

[[objects]]
name = "sheet"
source = "sheet.obj"
kind = "shell"
perturbations = { per_patch = 1, amplitude = 0.3, seed = 3 }
material = { youngs_modulus = 1e6, density = 200, thickness = 0.005 }
pins = [{ name = "top edge", region = { box = [[-1, 0.19, -1], [1, 0.21, 1]] } }]

[[colliders]]
kind = "ground"
height = -1.0
""")
    return folder / "sheet.toml"


def listening_addresses(port: int) -> set[str]:
    """IPv4/IPv6 addresses this machine listens on at TCP ``port`` (from /proc/net)."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        if not os.path.exists(table):
            continue
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            address, port_hex = local.rsplit(":", 1)
            if state != "0A" or int(port_hex, 16) != port:  # 0A: LISTEN
                continue
            raw = bytes.fromhex(address)
            if len(raw) == 4:
                found.add(".".join(str(b) for b in raw[::-1]))
            else:
                words = [raw[i:i + 4][::-1] for i in range(0, 16, 4)]
                found.add(":".join(b"".join(words).hex()[i:i + 4] for i in range(0, 32, 4)))
    return found


def project(client_camera, point: np.ndarray, width: int, height: int) -> tuple[float, float]:
    """Pixel (x right, y down) of a world point in a viser client's view (OpenCV camera)."""
    rotation = vtf.SO3(np.asarray(client_camera.wxyz)).as_matrix()
    p = rotation.T @ (np.asarray(point) - np.asarray(client_camera.position))
    focal = 0.5 * height / np.tan(0.5 * client_camera.fov)
    return 0.5 * width + focal * p[0] / p[2], 0.5 * height + focal * p[1] / p[2]


@pytest.fixture(scope="class")
def served(sheet_scene):
    """(viewer, browser, client) with the sheet scene served on a free port and opened in Chromium.
    Class-scoped: its simulation thread ends before the other tests start one (Warp's CPU tile
    kernels, which the solver uses, must not run in two threads at once)."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    if CHROMIUM is None or CHROMEDRIVER is None:
        missing_extra("Debian's chromium and chromedriver")
    sim = SceneSim(load_scene(sheet_scene), device="cpu", grab_slots=9)  # three point grabs
    viewer = Viewer(sim, port=0, level=3)
    viewer.start()
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
                 f"--window-size={WINDOW[0]},{WINDOW[1]}", "--disable-gpu-sandbox"):
        options.add_argument(flag)
    browser = webdriver.Chrome(options=options, service=Service(CHROMEDRIVER))
    try:
        browser.set_page_load_timeout(60)
        browser.set_script_timeout(30)
        browser.get(viewer.url)
        clients = wait_for(lambda: viewer.server.get_clients(), 60, "the browser to connect")
        client = next(iter(clients.values()))
        wait_for(lambda: client.camera.fov > 0, 60, "the browser's camera")
        yield viewer, browser, client
    finally:
        browser.quit()
        viewer.stop()


def canvas_view(browser):
    """(canvas element, its width and height in CSS pixels)."""
    from selenium.webdriver.common.by import By

    canvas = browser.find_element(By.TAG_NAME, "canvas")
    size = "const r = arguments[0].getBoundingClientRect(); return [r.width, r.height];"
    width, height = browser.execute_script(size, canvas)
    return canvas, width, height


def pointer(browser, canvas, steps):
    """Play pointer ``steps`` ("move", x, y) / ("down",) / ("up",) / ("pause", s) on the canvas, with
    x, y in pixels from its top-left corner."""
    from selenium.webdriver.common.actions.action_builder import ActionBuilder
    from selenium.webdriver.common.actions.pointer_input import PointerInput

    mouse = PointerInput("mouse", "mouse")
    actions = ActionBuilder(browser, mouse=mouse)
    rect = canvas.rect
    for step in steps:
        if step[0] == "move":
            actions.pointer_action.move_to_location(int(rect["x"] + step[1]), int(rect["y"] + step[2]))
        elif step[0] == "down":
            actions.pointer_action.pointer_down()
        elif step[0] == "up":
            actions.pointer_action.pointer_up()
        else:
            actions.pointer_action.pause(step[1])
    actions.perform()


def surface_pixel(viewer, client, width, height, x_fraction: float) -> tuple[np.ndarray, tuple[float, float]]:
    """A point on the drawn surface at ``x_fraction`` of the sheet's x extent (middle in z), and its pixel."""
    V, F = viewer._last_mesh
    lo, hi = V.min(axis=0), V.max(axis=0)
    target = np.array([lo[0] + x_fraction * (hi[0] - lo[0]), 0.5 * (lo[1] + hi[1]), 0.5 * (lo[2] + hi[2])])
    point = V[np.argmin(np.linalg.norm(V - target, axis=1))]
    return point, project(client.camera, point, width, height)


@pytest.mark.slow
class TestInBrowser:
    """One viewer and one browser for the three tests that use the page."""

    def test_canvas_shows_the_surface(self, served):
        from selenium.common.exceptions import TimeoutException

        viewer, browser, client = served
        canvas, width, height = canvas_view(browser)
        point, (px, py) = surface_pixel(viewer, client, width, height, 0.5)

        def drawn():
            try:
                image = iio.imread(canvas.screenshot_as_png)[..., :3].astype(float)
            except TimeoutException:  # a busy machine: the software renderer missed the deadline; retry
                return False
            scale = image.shape[1] / width  # device pixels per CSS pixel
            patch = image[int(py * scale) - 3:int(py * scale) + 4, int(px * scale) - 3:int(px * scale) + 4]
            background = np.median(image.reshape(-1, 3), axis=0)
            # not uniform, and the surface's pixel differs from the background
            return image.std() > 5.0 and np.abs(patch.mean(axis=(0, 1)) - background).max() > 20.0

        wait_for(drawn, 90, "the canvas to show the surface", interval=1.0)

    def test_browser_draws_with_the_exact_field_normals(self, served):
        viewer, browser, _client = served
        viewer.loop.set_paused(True)
        read = """
            const nodes = window.frepdViewerNodes && window.frepdViewerNodes();
            const surface = nodes && nodes["/surface/0"];
            let mesh = null;
            if (surface) surface.traverse((o) => { if (!mesh && o.isMesh) mesh = o; });
            const p = mesh && mesh.geometry.getAttribute("position"), n = mesh && mesh.geometry.getAttribute("normal");
            // once the page has hooked this mesh (at most one frame after it mounted)
            return p && n && mesh.frepdNormals ? [Array.from(p.array), Array.from(n.array)] : null;"""
        q = viewer.positions()
        obj, particles = viewer.sim.objects[0], viewer.sim.object_ranges[0]
        for level in (3, 2, 3):  # and after level changes, which replace the surface's mesh in the page
            viewer.mesher.set_level(level)
            viewer.loop.call(viewer.loop.publish).result(timeout=30)  # a frame to tessellate while paused
            # reference: the tessellation kernel's exact normals (float64) at the simulation's positions
            V, F, N = Tessellator(PatchField(obj, "cpu", "float64"), level).mesh(q[particles])

            def drawn(V=V):  # the browser's arrays once it shows the paused frame at this level
                arrays = browser.execute_script(read)
                if arrays is None or len(arrays[0]) != V.size or len(arrays[1]) != V.size:
                    return None
                return arrays if np.abs(np.reshape(arrays[0], (-1, 3)) - V).max() < 1e-5 else None
            _, normals = (np.reshape(a, (-1, 3)) for a in wait_for(drawn, 60, f"the browser to show level {level}"))
            np.testing.assert_allclose(normals, N, atol=1e-5)
        # and they are not what the browser would compute from the triangles (area-weighted face normals)
        faces = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
        averaged = np.zeros_like(V)
        for k in range(3):
            np.add.at(averaged, F[:, k], faces)
        averaged /= np.linalg.norm(averaged, axis=1)[:, None]
        turn = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", averaged, normals)), -1, 1)))
        assert turn.max() > 5.0, "the test surface is too flat to tell exact from averaged normals"
        viewer.loop.set_paused(False)

    def test_pointer_drag_moves_the_grabbed_point(self, served):
        viewer, browser, client = served
        canvas, width, height = canvas_view(browser)
        lift = 80  # pixels up the screen

        def settled():  # no vertex moved 1 mm over the next 6 simulated frames
            first, later = frames_later(viewer.loop, 6)
            return later.number >= first.number + 6 and np.abs(later.positions - first.positions).max() < 1e-3
        wait_for(settled, 30, "the sheet to settle")
        aimed, (px, py) = surface_pixel(viewer, client, width, height, 0.9)  # near the free edge
        steps = [("move", px, py), ("down",), ("pause", 0.2)]
        steps += [("move", px, py - lift * k / 8) for k in range(1, 9)] + [("pause", 0.3)]
        pointer(browser, canvas, steps)  # held at the end: the drag is still on
        slot = next(iter(wait_for(lambda: viewer.active_grabs(), 20, "the drag to grab a point")))
        start = next(iter(viewer.drags.values())).point  # the surface point under the pointer at the start
        size = np.linalg.norm(np.ptp(viewer._last_mesh[0], axis=0))
        assert np.linalg.norm(start - aimed) < 0.02 * size
        # the drag plane faces the camera: lifting the pointer pulls along the camera's up direction
        up = -vtf.SO3(np.asarray(client.camera.wxyz)).as_matrix()[:, 1]
        depth = np.linalg.norm(start - np.asarray(client.camera.position))
        expected = lift * depth * 2 * np.tan(0.5 * client.camera.fov) / height  # metres on the drag plane
        wait_for(lambda: (viewer.active_grabs()[slot] - start) @ up > 0.5 * expected, 30,
                 f"the grabbed point to follow the pointer {expected:.3f} m up")
        pointer(browser, canvas, [("up",)])
        wait_for(lambda: not viewer.active_grabs(), 20, "the release to let go")

    def test_click_grabs_with_a_gizmo(self, served):
        viewer, browser, client = served
        canvas, width, height = canvas_view(browser)
        viewer.loop.set_paused(True)  # a still surface: the pixel stays on the point it was aimed at

        def rewind():
            viewer.sim.reset()
            viewer.loop.publish()
        viewer.loop.call(rewind).result(timeout=30)
        wait_for(lambda: viewer.shown_frame == 0, 20, "the browser to show the reset surface")
        size = np.linalg.norm(np.ptp(viewer._last_mesh[0], axis=0))
        points = []
        for count, fraction in enumerate((0.6, 0.3), start=1):  # two grabs, the second off the first gizmo
            point, (px, py) = surface_pixel(viewer, client, width, height, fraction)
            for _attempt in range(3):  # a software-rendered page under load now and then drops a click
                pointer(browser, canvas, [("move", px, py), ("down",), ("pause", 0.05), ("up",)])
                end = time.monotonic() + 8.0
                while len(viewer.grabs) < count and time.monotonic() < end:
                    time.sleep(0.1)
                if len(viewer.grabs) >= count:
                    break
            assert len(viewer.grabs) == count, f"click {count} did not grab a point (or grabbed twice)"
            points.append(point)
        grabs = sorted(viewer.grabs.values(), key=lambda g: g.slot)
        assert len({g.slot for g in grabs}) == 2 and all(g.gizmo is not None for g in grabs)
        for grab, point in zip(grabs, points, strict=True):  # each the surface point under its click
            assert np.linalg.norm(grab.point - point) < 0.02 * size
            np.testing.assert_allclose(viewer.active_grabs()[grab.slot], grab.point, atol=1e-6)

        # drag the first gizmo's y arrow (the green one, up) 60 pixels up: its grab pulls its point up
        grab = grabs[0]
        viewer.loop.set_paused(False)
        start = grab.point
        shaft = np.asarray(grab.gizmo.position) + np.array([0.0, 0.5 * grab.gizmo.scale, 0.0])
        x, y = project(client.camera, shaft, width, height)
        steps = [("move", x, y), ("down",), ("pause", 0.2)] + [("move", x, y - 60 * k / 6) for k in range(1, 7)]
        pointer(browser, canvas, [*steps, ("pause", 0.3), ("up",)])
        wait_for(lambda: grab.gizmo.position[1] > shaft[1] - 0.5 * grab.gizmo.scale + 0.02, 20,
                 "the gizmo to move up")
        wait_for(lambda: viewer.active_grabs()[grab.slot][1] > start[1] + 0.02, 30, "the point to follow its gizmo")
        viewer.release_all()
        wait_for(lambda: not viewer.active_grabs(), 20, "the grabs to be released")
        viewer.loop.set_paused(False)


def test_ray_mesh_hit_finds_the_first_triangle():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [0, 1, 1]], float)
    F = np.array([[0, 1, 2], [3, 4, 5]])
    hit = ray_mesh_hit((0.2, 0.2, 3.0), (0, 0, -1), V, F)
    np.testing.assert_allclose(hit, (0.2, 0.2, 1.0), atol=1e-12)  # the nearer of two stacked triangles
    assert ray_mesh_hit((0.8, 0.8, 3.0), (0, 0, -1), V, F) is None  # outside both
    assert ray_mesh_hit((0.2, 0.2, -1.0), (0, 0, -1), V, F) is None  # both behind the ray


@pytest.mark.parametrize("host", ["127.0.0.1", "0.0.0.0"])
def test_binds_where_told_and_stops_every_thread(sheet_scene, host):
    before = set(threading.enumerate())
    viewer = Viewer(SceneSim(load_scene(sheet_scene), device="cpu", grab_slots=2), host=host, port=0, level=2)
    viewer.start()
    try:
        port = viewer.server.get_port()
        assert listening_addresses(port) == {host}
        wait_for(lambda: viewer.loop.frames.get()[0] > 2, 60, "the simulation to run")
    finally:
        viewer.stop()
    wait_for(lambda: not (set(threading.enumerate()) - before), 15, "every viewer thread to end")
    assert not listening_addresses(port)


@pytest.mark.slow
def test_cli_serves_loopback_and_stops_on_ctrl_c(sheet_scene):
    command = [sys.executable, "-c", "from frepd.cli import app; app()", "view", str(sheet_scene), "--port", "0",
               "--level", "2", "--paused"]  # paused: Ctrl-C does not wait for a step in progress
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(process.stdout.readline, "")), daemon=True)
    reader.start()
    try:
        url_line = wait_for(lambda: next((s for s in lines if "frepd viewer of" in s), None), 90, "the URL line")
        port = int(url_line.split("http://127.0.0.1:")[1].split()[0])
        assert listening_addresses(port) == {"127.0.0.1"}
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=30) == 0, "".join(lines)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(10)
    reader.join(10)
    assert any("viewer stopped" in s for s in lines), "".join(lines)
    assert not any("Traceback" in s for s in lines), "".join(lines)


def test_controls_change_the_running_simulation(sheet_scene):
    sim = SceneSim(load_scene(sheet_scene), device="cpu", grab_slots=2)
    viewer = Viewer(sim, port=0, level=2)
    controls = viewer.controls
    viewer.start()
    try:
        def next_frame(after: int):
            return wait_for(lambda: (f := viewer.loop.frames.get()[1]).number > after and f.stats and f, 60,
                            f"a frame after {after}")

        frame = next_frame(0)
        assert len(viewer._collider_nodes) == sim.model.collider_count  # the ground
        assert len(viewer._markers["/pins"].points) == int(sim.model.pinned_mask.sum())
        wait_for(lambda: all(word in viewer._overlay.content for word in
                             ("frames/s", "ms per step", "iterations", "gradient ratio", "guard restarts")), 10,
                 "the statistics overlay")
        controls["iterations"].value = 12
        frame = next_frame(next_frame(frame.number).number)  # one frame may have started before the change
        assert all(s.iterations <= 12 for s in frame.stats)

        elastic = {k: sim.model.group(k).weights.copy() for k in ("membrane", "bending") if sim.model.group(k)}
        controls["stiffness"].value = 2.5
        wait_for(lambda: all(np.allclose(sim.model.group(k).weights, 2.5 * w) for k, w in elastic.items()), 30,
                 "the elastic weights to scale")

        controls["method"].value = "chebyshev"  # from the scene's direct solver
        wait_for(lambda: sim.solver.method == "chebyshev", 30, "the global step to switch")
        frame = next_frame(next_frame(frame.number).number)
        assert frame.stats[-1].method == "chebyshev"

        controls["auto"].value = False
        controls["rho"].value, controls["gamma"].value = 0.95, 0.7
        frame = next_frame(next_frame(frame.number).number)
        assert sim.parameters == pytest.approx((0.95, 0.7))
        assert frame.stats[-1].gamma == pytest.approx(0.7)

        controls["level"].value = 4
        wait_for(lambda: viewer.mesher.meshes.get()[1].level == 4, 30, "a level-4 surface")
        patches = sim.objects[0].patch_count
        assert len(viewer.mesher.meshes.get()[1].meshes[0][1]) == 16 * patches  # L² triangles per patch

        controls["pause"].value = True  # a click
        wait_for(lambda: viewer.loop.paused, 10, "the pause")
        # a command runs on the simulation thread between frames: once it ran, no frame is in
        # progress; two more passes of the loop would each have simulated a frame unless paused
        viewer.loop.call(lambda: None).result(timeout=30)
        paused_at = viewer.loop.frames.get()[1].number
        for _ in range(2):
            viewer.loop.call(lambda: None).result(timeout=30)
        assert viewer.loop.frames.get()[1].number == paused_at
        controls["step"].value = True
        assert next_frame(paused_at).number == paused_at + 1
        controls["reset"].value = True
        wait_for(lambda: viewer.loop.frames.get()[1].number == 0, 30, "the reset")
    finally:
        viewer.stop()


def test_cli_refuses_an_address_it_cannot_listen_on(sheet_scene):
    from typer.testing import CliRunner

    from frepd.cli import app

    result = CliRunner().invoke(app, ["view", str(sheet_scene), "--host", "192.0.2.1"])  # TEST-NET-1: no one's
    assert result.exit_code == 2
    assert "--host 192.0.2.1: cannot listen on this address" in result.output
    assert "Traceback" not in result.output


def test_grab_point_pulls_the_patch_point_to_its_target(sheet_scene):
    sim = SceneSim(load_scene(sheet_scene), device="cpu", grab_slots=4)
    for _ in range(5):
        sim.step_frame()
    obj, particles = sim.objects[0], sim.object_ranges[0]
    tessellator = Tessellator(PatchField(obj, "cpu", "float64"), 4)  # an independent view of the surface
    rest, _, _ = tessellator.mesh()  # at rest every frame is the identity: the rest-space samples
    interior = np.flatnonzero(tessellator.sample_interior.numpy())
    # the material point on the highest bump in the lower half of the sheet (the top edge is pinned)
    lower = interior[rest[interior, 1] < -0.05]
    sample = int(lower[np.argmax(np.abs(rest[lower, 2]))])
    patch = int(tessellator.sample_patch.numpy()[sample])

    def point_now() -> np.ndarray:  # Φ_p(X) of that sample at the simulation's positions
        return tessellator.mesh(sim.positions()[particles])[0][sample]

    start = point_now()
    target = start + np.array([0.03, 0.04, 0.10])
    slot = sim.grab_point(start, start, stiffness=1e5, patch=(0, patch))
    assert sim.held_grabs() == [slot]
    np.testing.assert_allclose(sim.grab_position(slot), start, atol=1e-9)
    sim.move_grab(slot, target)
    for _ in range(40):
        sim.step_frame()
    now = point_now()
    np.testing.assert_allclose(sim.grab_position(slot), now, atol=1e-6)
    # the point went 11.5 cm and ends within 1 mm of the target (the soft pull against the sheet;
    # 0.03 mm here, where a grab of the nearest vertex leaves the point 18 mm off)
    assert np.linalg.norm(now - target) < 0.001, (now, target)
    assert (now - start) @ (target - start) > 0.95 * np.linalg.norm(target - start) ** 2

    sim.release(slot)
    assert sim.held_grabs() == []
    weights = sim.model.group("attachment").weights
    assert not weights[sim.grab_slots.start:sim.grab_slots.stop].any()
    with pytest.raises(FrepdInputError, match="not in use"):
        sim.move_grab(slot, target)
