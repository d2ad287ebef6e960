"""Scene files: validation messages (file, key path, what is expected; exit code 2, no
traceback, no run directory left behind), overrides, bundled scenes, the schema, SceneSim's
handles and grabs, and a quiet Warp."""

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from frepd.cli import app
from frepd.errors import FrepdInputError
from frepd.scene import SceneSim, bundled_scenes, load_scene
from frepd.scene.motion import motion_at

runner = CliRunner()

VALID = """
[simulation]
frames = 3

[[objects]]
name = "bar"
source = "beam"
transform = { scale = 0.5 }
material = { youngs_modulus = 1e5 }

[[objects.pins]]
name = "left end"
region = { box = [[-0.3, -1, -1], [-0.24, 1, 1]] }
"""

BAD = {
    "wrong type": ("frames = 3", 'frames = "many"', ["simulation.frames", "integer", "'many'"]),
    "unknown key": ("material = {", "matrial = {", ["objects.0", "unknown key 'matrial'", "did you mean 'material'"]),
    "missing file": ('source = "beam"', 'source = "no-such-mesh.obj"',
                     ["objects.0.source", "no-such-mesh.obj", "does not exist"]),
    "negative dt": ("frames = 3", "frames = 3\ndt = -0.01", ["simulation.dt", "greater than 0"]),
    "zero frames": ("frames = 3", "frames = 0", ["simulation.frames", "greater than 0"]),
    "empty pin region": ("[[-0.3, -1, -1], [-0.24, 1, 1]]", "[[5, 5, 5], [6, 6, 6]]",
                         ["objects.0.pins.0", "'left end'", "holds no vertex"]),
    "negative anderson window": ("frames = 3", "frames = 3\n[solver]\nanderson = -2",
                                 ["solver.anderson", "greater than or equal to 0"]),
    "amplitude too large": ("transform = {", "perturbations = { per_patch = 1, amplitude = 50 }\ntransform = {",
                            ["objects.0.perturbations.amplitude", "less than or equal to 10", "got 50"]),
    "too many per patch": ("transform = {", "perturbations = { per_patch = 100 }\ntransform = {",
                           ["objects.0.perturbations.per_patch", "less than or equal to 64"]),
    "too many in all": ("transform = {", "perturbations = { count = 10000000 }\ntransform = {",
                        ["objects.0.perturbations.count", "more than 64 per patch", "give at most"]),
    "source is a folder": ('source = "beam"', 'source = "."', ["objects.0.source", "is a folder"]),
    "name is a path": ('name = "bar"', 'name = "../bar"', ["objects.0.name", "should match pattern"]),
    "collider is not a mesh": ("frames = 3", 'frames = 3\n[[colliders]]\nkind = "mesh"\nsource = "scene.toml"',
                               ["colliders.0.source", "is not a surface mesh file", "'.toml'"]),
}


def write_scene(folder, text):
    path = folder / "scene.toml"
    path.write_text(textwrap.dedent(text))
    return path


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_scene_is_one_clear_message_exit_2_and_no_run_directory(tmp_path, case):
    old, new, expected = BAD[case]
    assert old in VALID
    path = write_scene(tmp_path, VALID.replace(old, new))
    out = tmp_path / "run"
    result = runner.invoke(app, ["run", str(path), "--out", str(out), "--quiet"])
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)
    message = " ".join(result.output.split())
    assert str(path) in message, message
    for part in expected:
        assert part in message, (part, message)
    assert not out.exists()


def test_valid_scene_with_a_mesh_collider_runs_and_writes_usd(tmp_path):
    import trimesh

    trimesh.creation.icosphere(subdivisions=2, radius=0.1).export(tmp_path / "ball.obj")
    out = tmp_path / "run"
    text = VALID + """
[[colliders]]
kind = "mesh"
source = "ball.obj"
transform = { translate = [0.1, 0.3, 0.0] }

[output]
usd = true
usd_level = 1
"""
    result = runner.invoke(app, ["run", str(write_scene(tmp_path, text)), "--out", str(out), "--quiet",
                                 "--set", "render.width=24", "--set", "render.height=16"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["files"]["usd"] == "scene.usda"
    assert (out / "scene.usda").read_text().count("timeSamples") >= 1


def test_overrides_apply_before_validation_and_name_bad_paths(tmp_path):
    path = write_scene(tmp_path, VALID)
    scene = load_scene(path, {"objects.0.material.density": 500, "solver.iterations": 7, "output.meshes.every": 2})
    assert scene.objects[0].material.density == 500 and scene.solver.iterations == 7
    assert scene.output.meshes.every == 2 and scene.path == path.resolve() and scene.base_dir == tmp_path.resolve()
    with pytest.raises(FrepdInputError, match=r"objects.0.material.density: input should be greater than 0"):
        load_scene(path, {"objects.0.material.density": -1})
    with pytest.raises(FrepdInputError, match=r"'objects' has 1 entries, so '3' is no index"):
        load_scene(path, {"objects.3.name": "x"})
    with pytest.raises(FrepdInputError, match="solver.rho"):
        load_scene(path, {"solver.rho": "fast"})
    with pytest.raises(FrepdInputError, match="colliders.0.radius"):
        load_scene(path, {"colliders": [{"kind": "sphere", "center": [0, 0, 0], "radius": -1}]})
    with pytest.raises(FrepdInputError, match="not a bundled scene"):
        load_scene("no-such-scene")


def test_bundled_scenes_are_listed_and_load_by_name():
    names = bundled_scenes()
    expected = {"paper-test-1", "paper-test-2", "paper-test-3", "spot-drop", "beam-twist", "sheet-drape", "organ-poke"}
    assert expected <= set(names) and all(names.values())
    for name in names:
        assert load_scene(name).objects
    result = runner.invoke(app, ["run", "--list"])
    assert result.exit_code == 0
    lines = result.output.strip().splitlines()
    assert [line.split()[0] for line in lines] == sorted(names)


def test_schema_command_prints_the_json_schema():
    result = runner.invoke(app, ["scene", "schema"])
    assert result.exit_code == 0
    schema = json.loads(result.output)
    assert {"simulation", "solver", "objects", "colliders", "camera", "render", "output"} <= set(schema["properties"])
    assert "youngs_modulus" in schema["$defs"]["Material"]["properties"]


def test_motion_keys_interpolate_linearly_from_rest():
    from frepd.scene.schema import Key

    keys = [Key(t=1.0, translate=(0, 2, 0), rotate_deg=(90, 0, 0)), Key(t=3.0, translate=(0, 2, 4))]
    move, turn = motion_at(keys, 0.5)
    assert np.allclose(move, (0, 1, 0)) and np.allclose(turn, (45, 0, 0))
    move, turn = motion_at(keys, 2.0)
    assert np.allclose(move, (0, 2, 2)) and np.allclose(turn, (45, 0, 0))
    assert np.allclose(motion_at(keys, 9.0)[0], (0, 2, 4))


def test_scene_sim_handles_pins_and_grabs(tmp_path):
    scene = load_scene(write_scene(tmp_path, VALID + """
[[objects.handles]]
region = { box = [[0.24, -1, -1], [0.3, 1, 1]] }
keys = [{ t = 1.0, translate = [0.0, 0.1, 0.0], rotate_deg = [90, 0, 0] }]
"""))
    sim = SceneSim(scene, "cpu", grab_slots=2)
    X = sim.positions()
    pinned = sim.model.pinned_mask
    assert pinned.sum() == 9 and np.all(X[pinned, 0] < -0.24)
    handle = sim.handles[0]
    sim._update_controls(0.0, 0.5)
    targets = sim.control.attachment_targets.numpy()[handle.slots.start:handle.slots.stop]
    rel = targets - handle.centroid - (0, 0.05, 0)
    rest = handle.rest - handle.centroid
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    assert np.allclose(rel, rest @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]]).T, atol=1e-6)

    vertex = sim.nearest_surface_vertex(X[5] + (0, 0, 0.001))
    assert vertex == 5
    slot = sim.grab(vertex, X[vertex] + (0, 0.05, 0), stiffness=1e3)
    assert sim.grab(6, X[6]) == 1 - slot
    with pytest.raises(FrepdInputError, match="grab slots are in use"):
        sim.grab(7, X[7])
    g = sim.model.group("attachment")
    assert sim.model.attachment_vertices[sim.grab_slots.start + slot] == vertex  # the group's are internal
    assert g.weights[sim.grab_slots.start + slot] == 1e3
    sim.move_grab(slot, X[vertex] + (0, 0.1, 0))
    sim.release(slot)
    assert sim.model.group("attachment").weights[sim.grab_slots.start + slot] == 0
    with pytest.raises(FrepdInputError, match="not in use"):
        sim.move_grab(slot, X[0])


@pytest.mark.slow
def test_warp_stays_quiet_and_info_says_why_cuda_is_not_usable():
    frepd = [sys.executable, "-c", "from frepd.cli import app; app()"]
    listed = subprocess.run([*frepd, "run", "--list"], capture_output=True, text=True, check=True)
    assert listed.stderr == "" and "Warp" not in listed.stdout and "spot-drop" in listed.stdout
    info = subprocess.run([*frepd, "info"], capture_output=True, text=True, check=True)
    assert info.stderr == "" and "initialized" not in info.stdout
    import warp as wp

    for part in ("frepd", f"Warp    {wp.__version__}", "Python", "NumPy", "devices", "CUDA", "TetGen"):
        assert part in info.stdout, part
    if not wp.is_cuda_available():
        assert "not usable: " in info.stdout


def test_scene_solver_takes_anderson_acceleration(tmp_path):
    """[solver] anderson = m reaches the PDSolver (AA in place of the Chebyshev weights: ρ = 0),
    and a short run with it keeps the pinned bar finite and near its rest length."""
    scene = load_scene(write_scene(tmp_path, VALID + """
[solver]
anderson = 5
"""))
    sim = SceneSim(scene, "cpu")
    assert sim.solver.anderson is not None and sim.solver.anderson.window == 5
    x0 = sim.positions()
    for _ in range(3):
        stats = sim.step_frame()
    x = sim.positions()
    assert np.isfinite(x).all() and all(not s.failed and s.rho == 0.0 for s in stats)
    assert np.ptp(x[:, 0]) == pytest.approx(np.ptp(x0[:, 0]), rel=0.05)


def test_the_draped_sheets_drawn_surface_stays_outside_the_sphere():
    """Contact holds vertices; the contact offsets (half the thickness, the perturbations' reach)
    keep the free-form surface between them out of the sphere too (it dipped 2.9 mm inside)."""
    from frepd.geometry.field import PatchField
    from frepd.geometry.tessellate import Tessellator

    sim = SceneSim(load_scene("sheet-drape"), "cpu")
    sphere = next(c for c in sim.colliders if c.kind == "sphere")
    for _ in range(12):  # lands on the sphere by frame 8
        sim.step_frame()
    q = sim.positions()
    surface = Tessellator(PatchField(sim.objects[0], "cpu", "float64"), 6).mesh(q)[0]
    gap = np.linalg.norm(surface - np.asarray(sphere.center), axis=1) - sphere.radius
    assert 0.0 < gap.min() < 0.003  # lying on it, not in it
    thickness = sim.scene.objects[0].material.thickness
    assert (np.linalg.norm(q - np.asarray(sphere.center), axis=1) - sphere.radius).min() > 0.5 * thickness - 1e-5


def test_export_and_render_take_a_run_directory_and_its_object(tmp_path):
    """``frepd export RUN`` / ``frepd render RUN``: every object of the run, or one of several
    with --object, each frame its own slice of the run's states."""
    scene = write_scene(tmp_path, VALID.replace("frames = 3", "frames = 2") + """
[[objects]]
name = "ball"
source = "spot"
transform = { size = 0.2, translate = [0, 0.5, 0] }
material = { youngs_modulus = 1e5 }
""")
    run_dir = tmp_path / "run"
    assert runner.invoke(app, ["run", str(scene), "--out", str(run_dir)]).exit_code == 0
    with np.load(run_dir / "states.npz") as data:
        frames, ranges = data["frames"], data["object_ranges"]
    both = tmp_path / "both.obj"
    result = runner.invoke(app, ["export", str(run_dir), "-o", str(both), "--level", "1"])
    assert result.exit_code == 0, result.output  # every object of the run, as its scene.usda holds them
    assert np.allclose(trimesh.load(both, process=False).vertices.min(axis=0), frames[-1].min(axis=0), atol=1e-4)
    for k, name in enumerate(("bar", "ball")):
        out = tmp_path / f"{name}.obj"
        result = runner.invoke(app, ["export", str(run_dir), "--object", name, "-o", str(out), "--level", "1"])
        assert result.exit_code == 0, result.output
        exported = trimesh.load(out, process=False)
        own = frames[-1, ranges[k, 0]:ranges[k, 1]]
        assert np.allclose(exported.vertices.min(axis=0), own.min(axis=0), atol=1e-4)  # level 1: the base mesh
    picture = tmp_path / "ball.png"
    result = runner.invoke(app, ["render", str(run_dir), "--object", "ball", "-o", str(picture), "--width", "16",
                                 "--height", "12", "--device", "cpu"])
    assert result.exit_code == 0 and picture.is_file(), result.output
    wrong = runner.invoke(app, ["export", str(run_dir), "--object", "cow", "-o", str(tmp_path / "c.obj")])
    assert wrong.exit_code == 2 and "no object 'cow'" in wrong.output
    bar = str(run_dir / "objects" / "bar.frep")
    alone = runner.invoke(app, ["export", bar, "--object", "bar", "-o", str(tmp_path / "a.obj")])
    assert alone.exit_code == 2 and "--object picks an object of a run directory" in alone.output
    other = runner.invoke(app, ["export", bar, "--state", str(run_dir), "--object", "ball",
                                "-o", str(tmp_path / "b.obj")])
    assert other.exit_code == 2 and "choose another with --object" in " ".join(other.output.split())
    own = runner.invoke(app, ["export", bar, "--state", str(run_dir), "--object", "bar", "-o", str(tmp_path / "o.obj")])
    assert own.exit_code == 0, own.output
