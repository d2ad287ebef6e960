"""frepd run: every bundled scene writes a valid run directory, the demo, the physics of each
scene asserted from its states, failed steps, and resume after Ctrl-C or SIGKILL bit for bit."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from frepd.cli import app
from frepd.errors import FrepdInputError
from frepd.io.export import load_states
from frepd.io.frep_format import load_frep
from frepd.run import run_scene
from frepd.scene import bundled_scenes, load_scene
from frepd.scene.motion import motion_at
from frepd.scene.objects import rotation_matrix

runner = CliRunner()
TINY = {"render.width": 32, "render.height": 24}
NO_PICTURES = {"output.video": False}


def states(out):
    return np.load(out / "states.npz")["frames"]


def check_run_directory(out, frames):
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["reason"] is None and summary["frames"] == frames
    lines = [json.loads(line) for line in (out / "stats.jsonl").read_text().splitlines()]
    assert [r["frame"] for r in lines] == list(range(frames))
    assert all(len(r["steps"]) == summary["substeps"] for r in lines[1:])
    ranges = np.load(out / "states.npz")["object_ranges"]
    q = states(out)
    assert q.shape == (frames, ranges[-1, 1], 3) and np.all(np.isfinite(q))
    for spec, (start, stop) in zip(summary["objects"], ranges, strict=True):
        obj, _, _ = load_frep(out / "objects" / f"{spec['name']}.frep")
        assert len(obj.vertices) == stop - start == spec["vertices"]
        assert np.allclose(obj.vertices, q[0, start:stop], atol=1e-6)
        assert load_states(out / "states.npz", ranges[-1, 1]).shape[0] == frames
    assert not list(out.rglob(".*.part*"))
    return summary


@pytest.mark.parametrize("name", sorted(bundled_scenes()))
def test_every_bundled_scene_runs_three_frames(tmp_path, name):
    out = tmp_path / name
    scene = load_scene(name, {**TINY, "output.frames": 2, "output.checkpoint_every": 2,
                              "output.meshes": {"every": 2, "level": 1}})
    run_scene(scene, out, frames=3)
    summary = check_run_directory(out, 3)
    assert (out / "video.mp4").stat().st_size > 0
    assert sorted(p.name for p in (out / "frames").iterdir()) == ["frame_0000.png", "frame_0002.png"]
    assert len(list((out / "meshes").glob("frame_0002_*.obj"))) == len(summary["objects"])
    assert [p.name for p in (out / "checkpoints").iterdir()] == ["frame_0002.npz"]


@pytest.mark.slow
def test_demo_writes_a_video_and_a_summary(tmp_path):
    out = tmp_path / "demo"
    result = runner.invoke(app, ["demo", "-o", str(out), "--frames", "5", "--quiet", "--set", "render.width=48",
                                 "--set", "render.height=33"])
    assert result.exit_code == 0, result.output
    summary = check_run_directory(out, 5)
    assert summary["objects"][0]["patches"] == 5856 and summary["objects"][0]["perturbations"] == 5856
    assert (out / "video.mp4").stat().st_size > 0
    again = runner.invoke(app, ["demo", "-o", str(out), "--frames", "2", "--quiet", "--set", "output.video=false"])
    assert again.exit_code == 0, again.output  # the demo replaces its earlier run
    assert json.loads((out / "summary.json").read_text())["frames"] == 2 and not (out / "video.mp4").exists()


def test_existing_run_is_not_overwritten_without_asking(tmp_path):
    (tmp_path / "keep.txt").write_text("mine")
    result = runner.invoke(app, ["run", "beam-twist", "--out", str(tmp_path), "--frames", "2"])
    assert result.exit_code == 2 and "already holds files" in result.output
    result = runner.invoke(app, ["run", "beam-twist", "--out", str(tmp_path), "--frames", "2", "--overwrite"])
    assert result.exit_code == 2 and "holds no frepd run" in result.output
    assert (tmp_path / "keep.txt").read_text() == "mine"


# -- physics of the bundled scenes --------------------------------------------------------
@pytest.mark.slow
def test_spot_drop_settles_as_an_elastic_solid(tmp_path):
    out = tmp_path / "spot"
    summary = run_scene(load_scene("spot-drop", NO_PICTURES), out, frames=45)
    assert summary["status"] == "finished", summary["reason"]
    q = states(out)
    rest_height = np.ptp(q[0, :, 1])
    assert q[:, :, 1].min() < 0.01  # it reached the ground
    assert np.all(np.ptp(q[-15:, :, 1], axis=1) >= 0.9 * rest_height)  # the last half second, wobbles included
    assert summary["inverted_elements"] == 0
    assert np.abs(q[-1, :, 1] - q[-2, :, 1]).max() < 0.01  # settling: under 1 cm per frame vertically


def test_beam_twist_follows_the_handle_while_held(tmp_path):
    out = tmp_path / "beam"
    scene = load_scene("beam-twist", NO_PICTURES)
    assert run_scene(scene, out, frames=41)["status"] == "finished"
    q = states(out)
    end = np.flatnonzero(q[0, :, 0] > 0.49)
    handle = scene.objects[0].handles[0]
    for frame in (15, 30, 40):
        expected = motion_at(handle.keys, frame / scene.simulation.fps)[1][0]
        rest = q[0, end][:, 1:] - q[0, end][:, 1:].mean(axis=0)
        now = q[frame, end][:, 1:] - q[frame, end][:, 1:].mean(axis=0)
        cross = rest[:, 0] * now[:, 1] - rest[:, 1] * now[:, 0]
        turned = np.degrees(np.arctan2(cross, (rest * now).sum(axis=1)))
        assert abs(np.median(turned) - expected) < 5.0, (frame, np.median(turned), expected)


@pytest.mark.slow
def test_sheet_drape_rests_on_the_sphere(tmp_path):
    out = tmp_path / "sheet"
    scene = load_scene("sheet-drape", NO_PICTURES)
    summary = run_scene(scene, out, frames=scene.simulation.frames)
    assert summary["status"] == "finished", summary["reason"]
    sphere = scene.colliders[0]
    q = states(out)
    distance = np.linalg.norm(q - np.asarray(sphere.center), axis=2)
    assert distance.min() > sphere.radius - 0.002  # never deeper than 2 mm inside
    top = np.argmin(np.linalg.norm(q[0][:, [0, 2]], axis=1))  # the vertex above the sphere's pole
    assert abs(distance[-1, top] - sphere.radius) < 0.01  # resting on it
    assert q[-1, :, 1].min() < sphere.center[1]  # draped over it
    assert np.abs(q[-1] - q[-2]).max() < 0.01


@pytest.mark.slow
def test_organ_poke_indents_without_entering_the_tool(tmp_path):
    out = tmp_path / "organ"
    scene = load_scene("organ-poke", NO_PICTURES)
    tool = scene.colliders[1]
    pressed = 42  # frame 1.4 s: the tool is at its lowest (keys 1.0 s to 1.5 s)
    summary = run_scene(scene, out, frames=pressed + 1)
    assert summary["status"] == "finished", summary["reason"]
    q = states(out)
    move, _ = motion_at(tool.keys, pressed / scene.simulation.fps)
    axis = rotation_matrix(tool.rotate_deg) @ np.array([0.0, 1.0, 0.0])
    center = np.asarray(tool.center) + move
    tip = center[1] - tool.half_height - tool.radius
    near_axis = np.linalg.norm(q[0][:, [0, 2]] - center[[0, 2]], axis=1) < tool.radius
    travel = q[0, near_axis, 1].max() - tip  # how far the tool reaches into the untouched surface
    assert travel > 0.01
    assert np.linalg.norm(q[pressed] - q[0], axis=1).max() >= 0.5 * travel
    # distance of every vertex to the tool's axis segment at the pressed frame
    rel = q[pressed] - center
    along = np.clip(rel @ axis, -tool.half_height, tool.half_height)
    distance = np.linalg.norm(rel - along[:, None] * axis, axis=1)
    assert distance.min() > tool.radius - 0.001


# -- failures, interruptions and resuming -------------------------------------------------
def test_failed_step_stops_the_run_with_frame_step_and_reason(tmp_path, monkeypatch):
    from frepd.solvers.pd import PDSolver

    original, calls = PDSolver.step, []

    def failing_step(self, *args, **kwargs):
        stats = original(self, *args, **kwargs)
        calls.append(1)
        return dataclasses.replace(stats, failed=True, reason="a test failure") if len(calls) == 5 else stats

    monkeypatch.setattr(PDSolver, "step", failing_step)
    out = tmp_path / "run"
    result = runner.invoke(app, ["run", "beam-twist", "--out", str(out), "--frames", "6", "--quiet",
                                 "--set", "render.width=24", "--set", "render.height=16"])
    assert result.exit_code == 1
    message = " ".join(result.output.split())
    assert "the solver failed at frame 3, step 0: a test failure" in message
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and "frame 3, step 0" in summary["reason"] and summary["frames"] == 3
    assert len((out / "stats.jsonl").read_text().splitlines()) == 3 and states(out).shape[0] == 3
    assert (out / "video.mp4").stat().st_size > 0


RESUME = {**TINY, "output.checkpoint_every": 8, "objects.0.handles.0.release": 0.4}  # let go at frame 12
RESUME_FRAMES = 40


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("reference") / "run"
    run_scene(load_scene("beam-twist", RESUME), out, frames=RESUME_FRAMES)
    return states(out)


def test_interrupted_run_resumes_bitwise(tmp_path, reference):
    out = tmp_path / "run"

    def interrupt(done, total):
        if done == 13:
            raise KeyboardInterrupt

    summary = run_scene(load_scene("beam-twist", RESUME), out, frames=RESUME_FRAMES, progress=interrupt)
    assert summary["status"] == "interrupted" and summary["frames"] == 13
    assert states(out).shape[0] == 13 and (out / "video.mp4").exists()
    assert [p.name for p in (out / "checkpoints").iterdir()] == ["frame_0008.npz"]
    summary = run_scene(load_scene("beam-twist", RESUME), out, frames=RESUME_FRAMES, resume=True)
    assert summary["status"] == "finished" and summary["resumed_from"] == 8
    check_run_directory(out, RESUME_FRAMES)
    assert np.array_equal(states(out), reference)


@pytest.mark.slow
def test_killed_run_resumes_bitwise(tmp_path, reference):
    out = tmp_path / "run"
    sets = [arg for key, value in RESUME.items() for arg in ("--set", f"{key}={value}")]
    command = [sys.executable, "-c", "from frepd.cli import app; app()", "run", "beam-twist", "--out", str(out),
               "--frames", str(RESUME_FRAMES), "--quiet", *sets]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    stats = out / "stats.jsonl"
    deadline = time.monotonic() + 120
    past_checkpoint = False
    while time.monotonic() < deadline and process.poll() is None:
        past_checkpoint = stats.exists() and len(stats.read_text().splitlines()) >= 11  # past frame 8's checkpoint
        if past_checkpoint:
            break
        time.sleep(0.01)
    # the kill must land mid-run: not before the first checkpoint, not after the child ended on its own
    assert past_checkpoint and process.poll() is None, f"the run ended or stalled before frame 11: {process.poll()}"
    os.kill(process.pid, signal.SIGKILL)
    assert process.wait() == -signal.SIGKILL, "the run finished before the kill: " + process.stderr.read().decode()
    assert not (out / "summary.json").exists()
    (checkpoint,) = (out / "checkpoints").glob("frame_*.npz")  # the older ones are dropped
    killed_at = int(checkpoint.stem.removeprefix("frame_"))
    assert killed_at % 8 == 0 and 8 <= killed_at < RESUME_FRAMES - 1
    result = runner.invoke(app, ["run", "beam-twist", "--out", str(out), "--frames", str(RESUME_FRAMES), "--resume",
                                 "--quiet", *sets])
    assert result.exit_code == 0, result.output
    # it continued from that checkpoint, not from the start (which would match bitwise too)
    assert json.loads((out / "summary.json").read_text())["resumed_from"] == killed_at
    check_run_directory(out, RESUME_FRAMES)
    assert np.array_equal(states(out), reference)


@pytest.mark.parametrize("checkpoint_every", [1, 0])
def test_resume_refuses_another_scene_and_leaves_the_run_as_it_was(tmp_path, checkpoint_every):
    """With or without a checkpoint: a run of another scene is never continued or replaced."""
    out = tmp_path / "run"
    run_scene(load_scene("beam-twist", {**TINY, "output.checkpoint_every": checkpoint_every}), out, frames=2)
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    result = runner.invoke(app, ["run", "beam-twist", "--out", str(out), "--resume", "--quiet",
                                 "--set", f"output.checkpoint_every={checkpoint_every}",
                                 "--set", "objects.0.material.density=500", *[
                                     arg for key, value in TINY.items() for arg in ("--set", f"{key}={value}")]])
    assert result.exit_code == 2 and "different scene" in result.output
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before  # summary too


def test_resume_without_a_checkpoint_starts_over_and_refuses_a_folder_without_a_run(tmp_path):
    out = tmp_path / "run"
    scene = {**TINY, "output.checkpoint_every": 0}
    first = run_scene(load_scene("beam-twist", scene), out, frames=2)
    again = run_scene(load_scene("beam-twist", scene), out, frames=3, resume=True)
    assert again["resumed_from"] is None and again["frames"] == 3 and first["frames"] == 2
    check_run_directory(out, 3)
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(FrepdInputError, match="holds no frepd run"):
        run_scene(load_scene("beam-twist", scene), other, frames=2, resume=True)
    assert [p.name for p in other.iterdir()] == ["notes.txt"]
