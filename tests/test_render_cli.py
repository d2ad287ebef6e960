"""``frepd render``: a run drawn as the run drew it, the floor under a bare object's lowest
reach, ``--ground`` and ``--supersample``, and the last frame's PNG of a run."""

import imageio.v3 as iio
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from frepd.cli import app
from frepd.geometry.field import PatchField
from frepd.geometry.generate import grid_shell, random_perturbations
from frepd.geometry.tessellate import Tessellator
from frepd.io.frep_format import save_frep
from frepd.render.framing import lowest_reach

runner = CliRunner()
FRAMES = 12


def invoke(*args: str):
    result = runner.invoke(app, [str(a) for a in args])
    return result, " ".join(result.output.split())


def picture(path) -> np.ndarray:
    return iio.imread(path).astype(np.float64)


@pytest.fixture(scope="module")
def sheet_run(tmp_path_factory):
    """sheet-drape (a sheet falling on a sphere over a ground plane) at 160 × 120, a PNG every 4th frame."""
    out = tmp_path_factory.mktemp("runs") / "sheet"
    result, text = invoke("run", "sheet-drape", "--out", out, "--frames", FRAMES, "--device", "cpu", "--quiet",
                          "--set", "render.width=160", "--set", "render.height=120", "--set", "output.frames=4",
                          "--set", "output.video=false")
    assert result.exit_code == 0, text
    return out


def test_a_run_writes_the_png_of_its_last_frame(sheet_run):
    assert sorted(p.name for p in (sheet_run / "frames").iterdir()) == [
        "frame_0000.png", "frame_0004.png", "frame_0008.png", f"frame_{FRAMES - 1:04d}.png"]


@pytest.mark.parametrize("frame", [4, None])
def test_render_of_a_run_draws_the_runs_own_picture(sheet_run, tmp_path, frame):
    """Its colliders (the sphere), its ground, its camera and its size: the run's own PNG of that
    frame to within anti-aliasing noise (a checkerboard under the sheet, no sphere and another
    camera differed by 16 of 255 per pixel)."""
    out = tmp_path / "r.png"
    args = ["render", sheet_run, "-o", out, "--device", "cpu"] + ([] if frame is None else ["--frame", frame])
    result, text = invoke(*args)
    assert result.exit_code == 0, text
    own = picture(sheet_run / "frames" / f"frame_{FRAMES - 1 if frame is None else frame:04d}.png")
    drawn = picture(out)
    assert drawn.shape == own.shape == (120, 160, 3)
    assert np.abs(drawn - own).mean() < 2.0


def test_render_of_a_run_draws_its_moving_tool(tmp_path):
    """organ-poke: the camera framed on the handle's keys and the capsule tool, drawn where it
    was at that frame's time."""
    out = tmp_path / "poke"
    result, text = invoke("run", "organ-poke", "--out", out, "--frames", 6, "--device", "cpu", "--quiet",
                          "--set", "render.width=80", "--set", "render.height=60", "--set", "output.frames=5",
                          "--set", "output.video=false")
    assert result.exit_code == 0, text
    for frame in (0, 5):
        result, text = invoke("render", out, "-o", tmp_path / "p.png", "--frame", frame, "--device", "cpu")
        assert result.exit_code == 0, text
        assert np.abs(picture(tmp_path / "p.png") - picture(out / "frames" / f"frame_{frame:04d}.png")).mean() < 2.0


def test_render_of_a_run_takes_overrides(sheet_run, tmp_path):
    """--width/--height, --camera and --ground none override the run's; --object draws one object."""
    own = picture(sheet_run / "frames" / "frame_0008.png")
    for extra, shape in ((["--width", 80, "--height", 50], (50, 80, 3)), (["--ground", "none"], own.shape),
                         (["--camera", "0,2,3:0,0,0"], own.shape), (["--object", "sheet"], own.shape)):
        out = tmp_path / "o.png"
        result, text = invoke("render", sheet_run, "-o", out, "--frame", 8, "--device", "cpu", *extra)
        assert result.exit_code == 0, text
        drawn = picture(out)
        assert drawn.shape == shape
        if extra[0] in ("--ground", "--camera"):
            assert np.abs(drawn - own).mean() > 2.0, extra
    result, text = invoke("render", sheet_run, "-o", tmp_path / "x.png", "--object", "cow")
    assert result.exit_code == 2 and "has no object 'cow'" in text


def dented_sheet():
    """A 1 m sheet in the xz plane whose dents reach centimetres below its vertices."""
    obj = grid_shell((6, 6), 1.0 / 6)
    obj.perturbations = random_perturbations(obj, None, 2, 0.6, seed=3)
    return obj


def dense_lowest(obj, q) -> float:
    """The lowest y (m) of the float64 level-24 tessellation of ``obj`` at positions ``q``."""
    return float(Tessellator(PatchField(obj, "cpu", "float64"), 24).mesh(q)[0][:, 1].min())


def test_lowest_reach_lies_below_the_whole_surface():
    """The floor bound holds at rest (the dents reach down), upside down (the bumps do) and
    sheared and bent, and it lies below them where 1 mm under the lowest vertex would cut them."""
    obj = dented_sheet()
    X = obj.vertices
    flipped = X @ Rotation.from_euler("x", 180, degrees=True).as_matrix().T
    bent = X + np.c_[0.2 * X[:, 2], 0.3 * X[:, 0] ** 2, np.zeros(len(X))]
    for q in (X, flipped, bent):
        lowest = dense_lowest(obj, q)
        assert lowest < q[:, 1].min() - 1e-3  # the old floor would cut the surface
        bound = lowest_reach(obj, [q])
        assert bound <= lowest + 1e-6
        assert bound > lowest - 0.01  # and not far below it


def test_render_ground_options(tmp_path):
    """--ground auto puts the floor at lowest_reach (less 1e-4 of the object's size), none draws
    no floor, a height puts it there; bad values are refused in one sentence."""
    obj = dented_sheet()
    path = tmp_path / "dented.frep"
    save_frep(obj, path)

    def draw(*extra):
        out = tmp_path / f"g{len(list(tmp_path.iterdir()))}.png"
        result, text = invoke("render", path, "-o", out, "--width", 64, "--height", 48, "--device", "cpu", *extra)
        assert result.exit_code == 0, text
        return picture(out)

    floor = lowest_reach(obj, [obj.vertices]) - 1e-4 * np.linalg.norm(np.ptp(obj.vertices, axis=0))
    auto = draw()
    assert np.array_equal(auto, draw("--ground", repr(float(floor))))
    assert not np.array_equal(auto, draw("--ground", "none"))
    assert not np.array_equal(auto, draw("--ground", "-0.5"))
    for bad in ("abc", "nan", "inf", ""):
        result, text = invoke("render", path, "-o", tmp_path / "bad.png", "--ground", bad)
        assert result.exit_code == 2 and "--ground" in text and "give auto, none or the height" in text, text
        assert "Traceback" not in result.output


def test_render_supersample(tmp_path):
    """--supersample N averages N × N rays per pixel: the picture is the N × N block average of
    a picture N times larger drawn with one ray per pixel (--supersample 1, no anti-aliasing);
    the default is 2; 0 and 9 are refused."""
    path = tmp_path / "dented.frep"
    save_frep(dented_sheet(), path)

    def draw(width: int, height: int, *extra) -> np.ndarray:
        out = tmp_path / f"s{len(list(tmp_path.iterdir()))}.png"
        result, text = invoke("render", path, "-o", out, "--width", width, "--height", height, "--device", "cpu",
                              *extra)
        assert result.exit_code == 0, text
        return picture(out)

    for n in (2, 3):
        fine = draw(64 * n, 48 * n, "--supersample", 1)
        blocks = fine.reshape(48, n, 64, n, 3).mean(axis=(1, 3))
        averaged = draw(64, 48, "--supersample", n)
        assert np.abs(averaged - blocks).mean() < 1.0, n
        assert np.abs(averaged - fine[n // 2::n, n // 2::n]).mean() > 1.0  # not one ray per pixel
    assert np.array_equal(draw(64, 48), draw(64, 48, "--supersample", 2))
    for bad in (0, 9):
        result, text = invoke("render", path, "-o", tmp_path / "bad.png", "--supersample", bad)
        assert result.exit_code == 2 and f"--supersample {bad}: give the rays per pixel side" in text, text
