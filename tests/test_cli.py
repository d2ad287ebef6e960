"""The command line: the convergence benchmark's JSON, clear errors, outputs checked before any work
and written atomically for every command, videos of any size."""

import json
import re
from pathlib import Path

import imageio.v3 as iio
import meshio
import numpy as np
import pytest
import warp as wp
from conftest import BUNDLED, DATA, box_tets
from typer.testing import CliRunner

import frepd
from frepd.cli import app
from frepd.errors import FrepdInputError
from frepd.io.frep_format import load_frep
from frepd.render.output import VideoWriter

HOSTILE = DATA / "hostile"

runner = CliRunner()


@pytest.mark.slow
def test_bench_convergence_writes_the_documented_json(tmp_path):
    rest, tets = box_tets(2)
    mesh = tmp_path / "box.vtk"
    meshio.write(mesh, meshio.Mesh(rest, [("tetra", tets)]))
    out, plot = tmp_path / "bench.json", tmp_path / "bench.png"
    result = runner.invoke(app, ["bench", "convergence", "--mesh", str(mesh), "--stiffness", "1e4", "1e5",
                                 "--solvers", "jacobi,chebyshev,direct", "--iterations", "40",
                                 "--json", str(out), "--plot", str(plot)])
    assert result.exit_code == 0, result.output
    doc = json.loads(out.read_text())
    assert {"mesh", "vertices", "tets", "device", "dt", "cases"} <= doc.keys()
    assert doc["tets"] == len(tets) and doc["dt"] == 1 / 30
    assert [c["stiffness"] for c in doc["cases"]] == [1e4, 1e5]
    for case in doc["cases"]:
        assert {"stiffness", "rho", "gamma", "solvers", "reference_energy"} <= case.keys()
        for name in ("jacobi", "chebyshev", "direct"):
            run = case["solvers"][name]
            assert set(run["iterations_to"]) == {"1e-2", "1e-3", "1e-4"}
            assert len(run["energy"]) == 41 and run["ms_per_iteration"] > 0
            assert run["energy"][0] > case["reference_energy"]
        assert case["solvers"]["direct"]["iterations_to"]["1e-3"] is not None
    assert plot.stat().st_size > 10_000


def test_bad_mesh_gives_one_line_error(tmp_path):
    result = runner.invoke(app, ["bench", "convergence", "--mesh", str(tmp_path / "nope.obj"),
                                 "--json", str(tmp_path / "x.json")])
    assert result.exit_code == 2
    assert "does not exist" in result.output and "Traceback" not in result.output


def test_unknown_solver_is_refused(tmp_path):
    result = runner.invoke(app, ["bench", "convergence", "--mesh", "x.vtk", "--solvers", "magic",
                                 "--json", str(tmp_path / "x.json")])
    assert result.exit_code == 2 and "unknown solver 'magic'" in result.output


# -- outputs: checked before any work, written atomically, never a traceback ----------------
PAPER3 = BUNDLED / "paper_test3.frep"


@pytest.fixture(scope="module")
def places(tmp_path_factory):
    """An existing folder, a plain file (nothing can be written under it), a mesh and a run-free frep."""
    root = tmp_path_factory.mktemp("places")
    (root / "folder").mkdir()
    (root / "afile").write_text("x")
    rest, tets = box_tets(2)
    meshio.write(root / "box.vtk", meshio.Mesh(rest, [("tetra", tets)]))
    return root


def bad_outputs(root, suffix):
    """(label, path) of outputs that cannot be written: an existing folder, a path under a file,
    and a folder where no file can be created (/proc)."""
    return [("folder", root / "folder"), ("under a file", root / "afile" / f"x{suffix}"),
            ("unwritable", Path("/proc") / f"frepd-test{suffix}")]


COMMANDS = {
    "make": (lambda r, out: ["make", "--paper-test", "3", "-o", str(out)], ".frep"),
    "export": (lambda r, out: ["export", str(PAPER3), "-o", str(out)], ".obj"),
    "render": (lambda r, out: ["render", str(PAPER3), "-o", str(out), "--width", "8", "--height", "8",
                               "--device", "cpu"], ".png"),
    "bench convergence": (lambda r, out: ["bench", "convergence", "--mesh", str(r / "box.vtk"), "--stiffness",
                                          "1e4", "--solvers", "jacobi", "--iterations", "2", "--json", str(out)],
                          ".json"),
    "bench render": (lambda r, out: ["bench", "render", "--object", str(PAPER3), "--sizes", "8x8", "--level", "1",
                                     "--repeats", "1", "--json", str(out)], ".json"),
    "bench soak": (lambda r, out: ["bench", "soak", "--steps", "1", "--json", str(out)], ".json"),
    "bench reliability": (lambda r, out: ["bench", "reliability", "--no-resume", "--corpus", str(HOSTILE),
                                          "--json", str(out)], ".json"),
    "demo": (lambda r, out: ["demo", "-o", str(out), "--frames", "2", "--device", "cpu", "--quiet"], ""),
    "run": (lambda r, out: ["run", "spot-drop", "--out", str(out), "--frames", "2", "--device", "cpu", "--quiet"],
            ""),
}
# A run directory (no suffix) may be an existing folder, so "folder" applies to file outputs only.
UNWRITABLE_CASES = [(command, kind) for command, (_, suffix) in COMMANDS.items()
                    for kind in ("folder", "under a file", "unwritable") if suffix or kind != "folder"]


@pytest.mark.parametrize("command, kind", UNWRITABLE_CASES)
def test_unwritable_output_is_refused_before_any_work(places, command, kind):
    make_args, suffix = COMMANDS[command]
    out = dict(bad_outputs(places, suffix))[kind]
    before = sorted(p.name for p in places.rglob("*"))
    result = runner.invoke(app, make_args(places, out))
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output and isinstance(result.exception, SystemExit)
    assert str(out.name) in " ".join(result.output.split())
    assert sorted(p.name for p in places.rglob("*")) == before  # nothing written, no temporary file left


def test_make_refuses_other_file_types_and_conflicting_counts(tmp_path):
    for args, message in [(["--paper-test", "3", "-o", str(tmp_path / "out.txt")], "unsupported file type '.txt'"),
                          ([str(BUNDLED / "spot.obj"), "--perturbations", "3", "--per-patch", "1", "-o",
                            str(tmp_path / "o.frep")], "not both"),
                          ([str(BUNDLED / "spot.obj"), "--amplitude", "1e6", "-o", str(tmp_path / "o.frep")],
                           "--amplitude 1000000.0"),
                          ([str(BUNDLED / "spot.obj"), "--mesher", "gmsh", "-o", str(tmp_path / "o.frep")],
                           "--mesher 'gmsh'")]:
        result = runner.invoke(app, ["make", *args])
        assert result.exit_code == 2 and message in " ".join(result.output.split()), result.output
    assert list(tmp_path.iterdir()) == []


@pytest.fixture(scope="module")
def three_states(tmp_path_factory):
    """Three frames of paper test 3 lifted and tilted: a state file to render as a video."""
    obj, _, _ = load_frep(PAPER3)
    q = np.stack([obj.vertices + [0.0, 0.05 * k, 0.0] for k in range(3)])
    path = tmp_path_factory.mktemp("states") / "states.npz"
    np.savez(path, frames=q)
    return path


@pytest.mark.parametrize("suffix, shape", [(".mp4", (48, 66, 3)), (".gif", (47, 65, 3))])
def test_odd_video_sizes_give_playable_videos(tmp_path, three_states, suffix, shape):
    """65×47 frames: H.264 needs even sides, so the MP4 is padded by one row and column; the GIF keeps them."""
    out = tmp_path / f"o{suffix}"
    result = runner.invoke(app, ["render", str(PAPER3), "--state", str(three_states), "-o", str(out),
                                 "--width", "65", "--height", "47", "--device", "cpu", "--fps", "10"])
    assert result.exit_code == 0, result.output
    frames = iio.imread(out, index=None)
    assert frames.shape[0] == 3 and frames.shape[1:] == shape
    assert frames[0].std() > 1 and not np.array_equal(frames[0], frames[2])  # pictures, and they move
    assert [p.name for p in tmp_path.iterdir()] == [out.name]


@pytest.mark.parametrize("suffix, fps", [(".gif", "-1"), (".mp4", "0"), (".gif", "100"), (".mp4", "nan")])
def test_bad_frame_rates_are_refused_before_rendering(tmp_path, suffix, fps):
    result = runner.invoke(app, ["render", str(PAPER3), "-o", str(tmp_path / f"o{suffix}"), f"--fps={fps}"])
    assert result.exit_code == 2 and "--fps" in result.output, result.output
    assert list(tmp_path.iterdir()) == []


def test_video_writer_never_leaves_an_empty_or_partial_file(tmp_path):
    out = tmp_path / "v.mp4"
    with pytest.raises(FrepdInputError, match="no video was written"):
        with VideoWriter(out, 30):
            pass
    with pytest.raises(KeyError):
        with VideoWriter(out, 30) as video:
            video.append(np.zeros((9, 9, 3), np.uint8))
            raise KeyError("stopped half-way")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("device, message", [("cuda:0", "cuda:0"), ("gpu", "'gpu' is not a device name"),
                                             ("CPU", "'CPU' is not a device name")])
def test_finalize_on_an_unusable_device_is_one_sentence(device, message):
    if device.startswith("cuda") and wp.is_cuda_available():
        pytest.skip("this machine has a GPU")
    rest, tets = box_tets(1)
    builder = frepd.ModelBuilder()
    builder.add_solid(rest, tets, frepd.Material(stiffness=1e4))
    with pytest.raises(FrepdInputError, match=re.escape(message)) as err:
        builder.finalize(device=device)
    assert "\n" not in str(err.value)
    with pytest.raises(FrepdInputError, match="'float16' is not supported"):
        builder.finalize(device="cpu", precision="float16")


def test_demo_with_a_rejected_argument_leaves_nothing(tmp_path):
    out = tmp_path / "demo"
    result = runner.invoke(app, ["demo", "-o", str(out), "--frames", "2", "--device", "gpu"])
    assert result.exit_code == 2 and "Traceback" not in result.output, result.output
    assert not out.exists() or not any(out.rglob("*"))


@pytest.mark.parametrize("args, message", [(["--plot", "o.xyz"], "--plot"), (["--solvers", ""], "--solvers")])
def test_bench_convergence_refuses_bad_plot_and_solver_lists_before_work(places, tmp_path, args, message):
    extra = [str(tmp_path / a) if a == "o.xyz" else a for a in args]
    result = runner.invoke(app, ["bench", "convergence", "--mesh", str(places / "box.vtk"), "--stiffness", "1e4",
                                 "--iterations", "2", "--json", str(tmp_path / "b.json"), *extra])
    assert result.exit_code == 2 and message in result.output, result.output
    assert list(tmp_path.iterdir()) == []


def all_commands(group, path=()):
    """(path, click command) of every command under a click group."""
    for name, command in group.commands.items():
        if hasattr(command, "commands"):
            yield from all_commands(command, (*path, name))
        else:
            yield (*path, name), command


def test_help_wraps_to_the_terminal_and_flags_show_no_type():
    """Descriptions are wrapped by the terminal's width, not by their source's line breaks (a
    wide terminal shows each command's description on one line), and flags take no <bool>."""
    import typer

    wide = runner.invoke(app, ["--help"], env={"COLUMNS": "250"}).output
    root = typer.main.get_command(app)
    for name, command in root.commands.items():
        first = " ".join(command.help.split("\n\n")[0].split())
        assert any(first in line for line in wide.splitlines()), f"{name}: {first!r} is broken across lines"
    narrow = runner.invoke(app, ["--help"], env={"COLUMNS": "60"}).output
    assert max(len(line) for line in narrow.splitlines()) <= 60
    for path, _ in all_commands(root):
        output = runner.invoke(app, [*path, "--help"], env={"COLUMNS": "120"}).output
        assert "<bool>" not in output, path


def test_the_soak_runs_at_the_solvers_default_tolerance(tmp_path):
    out = tmp_path / "soak.json"
    result = runner.invoke(app, ["bench", "soak", "--steps", "1", "--json", str(out)])
    assert result.exit_code == 0, result.output
    record = json.loads(out.read_text())
    assert record["overrides"]["solver.tolerance"] == 1e-3
    # and docs/reliability.md says at what tolerance its soak ran
    from frepd.bench.reliability_page import _soak_section

    assert "with `solver.tolerance = 0.001`, no input after the start" in " ".join(_soak_section(record))
    result = runner.invoke(app, ["bench", "soak", "--steps", "1", "--tolerance", "0", "--json", str(out)])
    assert result.exit_code == 0 and "solver.tolerance" not in json.loads(out.read_text())["overrides"]
    for bad in ("1.5", "-1e-3", "nan"):
        result = runner.invoke(app, ["bench", "soak", "--steps", "1", "--tolerance", bad])
        assert result.exit_code == 2 and f"--tolerance {float(bad)}" in " ".join(result.output.split()), result.output
