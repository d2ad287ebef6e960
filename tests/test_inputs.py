"""Bad input gets one clear sentence naming what is wrong."""

from pathlib import Path

import numpy as np
import pytest
from conftest import DATA, box_tets

import frepd
from frepd.errors import FrepdInputError
from frepd.io.meshes import load_solid, load_surface

SOFT = frepd.Material(stiffness=1e4)


def one_sentence(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert "\n" not in msg and len(msg) < 300
    return msg


def test_degenerate_tet_is_named():
    rest, tets = box_tets(1)
    rest = np.vstack([rest, rest[:1] + 0.5 * (rest[1] - rest[0])])
    tets = np.vstack([tets, [[0, 1, len(rest) - 1, 1]]])
    with pytest.raises(FrepdInputError) as e:
        frepd.ModelBuilder().add_solid(rest, tets, SOFT)
    assert "tetrahedron 6" in one_sentence(e) and "zero volume" in str(e.value)


def test_inverted_rest_tets_are_rewound():
    rest, tets = box_tets(1)
    b = frepd.ModelBuilder(gravity=(0, 0, 0))
    b.add_solid(rest, tets[:, [0, 2, 1, 3]], SOFT)
    model = b.finalize()
    T = model.tets
    Dm = np.stack([rest[T[:, k]] - rest[T[:, 0]] for k in (1, 2, 3)], axis=2)
    assert np.all(np.linalg.det(Dm) > 0)


@pytest.mark.parametrize("bad", ["index", "nan", "shape"])
def test_bad_arrays(bad):
    rest, tets = box_tets(1)
    if bad == "index":
        tets = tets.copy()
        tets[2, 3] = 99
        match = "element 2"
    elif bad == "nan":
        rest = rest.copy()
        rest[4, 1] = np.nan
        match = "row 4"
    else:
        tets = tets[:, :3]
        match = "shape"
    with pytest.raises(FrepdInputError, match=match) as e:
        frepd.ModelBuilder().add_solid(rest, tets, SOFT)
    one_sentence(e)


@pytest.mark.parametrize("kwargs, field", [
    ({"stiffness": -1.0}, "stiffness"), ({"youngs_modulus": float("nan")}, "youngs_modulus"),
    ({"stiffness": 1.0, "youngs_modulus": 1.0}, "exactly one"), ({"youngs_modulus": 1e5, "poisson_ratio": 0.5},
                                                                 "poisson_ratio"),
    ({"stiffness": 1.0, "density": 0.0}, "density"), ({"stiffness": 1.0, "strain_limits": (1.2, 1.5)},
                                                     "strain_limits"),
])
def test_impossible_materials(kwargs, field):
    with pytest.raises(FrepdInputError, match=field) as e:
        frepd.Material(**kwargs)
    one_sentence(e)


def test_solver_parameters_are_checked():
    rest, tets = box_tets(1)
    b = frepd.ModelBuilder()
    b.add_solid(rest, tets, SOFT)
    model = b.finalize()
    for kwargs, match in [({"method": "gauss"}, "unknown global step"), ({"rho": 1.5}, "rho"),
                          ({"gamma": "fast"}, "gamma"), ({"iterations": 0}, "iterations")]:
        with pytest.raises(FrepdInputError, match=match):
            frepd.PDSolver(model, **kwargs)
    solver = frepd.PDSolver(model)
    with pytest.raises(FrepdInputError, match="dt"):
        solver.step(model.state(), model.state(), None, float("nan"))
    with pytest.raises(FrepdInputError, match="finite"):
        model.state(np.full_like(rest, np.nan))


def test_open_surface_refused_as_solid():
    path = DATA / "spot_open.obj"
    with pytest.raises(FrepdInputError) as e:
        load_solid(path)
    msg = one_sentence(e)
    assert "open" in msg and "shell" in msg


def test_bad_files(tmp_path):
    with pytest.raises(FrepdInputError, match="does not exist"):
        load_surface(tmp_path / "missing.obj")
    junk = tmp_path / "junk.obj"
    junk.write_bytes(b"\x00\x01garbage\xff" * 10)
    with pytest.raises(FrepdInputError, match="junk.obj"):
        load_surface(junk)
    with pytest.raises(FrepdInputError, match="does not exist"):
        load_solid(tmp_path / "x.xyz")
    with pytest.raises(FrepdInputError, match="is a folder, not a file"):
        load_solid(tmp_path)
    (tmp_path / "x.xyz").write_text("1 2 3")
    with pytest.raises(FrepdInputError, match="unknown mesh type"):
        load_solid(tmp_path / "x.xyz")
    vtk = tmp_path / "bad.vtk"
    vtk.write_text("# vtk DataFile Version 2.0\nnot really\nASCII\n")
    with pytest.raises(FrepdInputError, match="bad.vtk"):
        load_solid(vtk)


def test_massless_vertex_and_empty_model():
    rest, tets = box_tets(1)
    b = frepd.ModelBuilder()
    b.add_solid(np.vstack([rest, [[5.0, 5.0, 5.0]]]), tets, SOFT)
    with pytest.raises(FrepdInputError, match="vertex 8"):
        b.finalize()
    with pytest.raises(FrepdInputError, match="empty"):
        frepd.ModelBuilder().finalize()


def test_a_missing_dependency_names_the_package_to_install(tmp_path, monkeypatch):
    """trimesh reads text meshes through charset_normalizer: without it the sentence names the
    pip package, not the exception class."""
    import trimesh

    def without_charset_normalizer(*args, **kwargs):
        raise ModuleNotFoundError("No module named 'charset_normalizer'", name="charset_normalizer")

    monkeypatch.setattr(trimesh, "load", without_charset_normalizer)
    with pytest.raises(FrepdInputError) as e:
        load_surface(DATA / "spot_open.obj")
    msg = one_sentence(e)
    assert "pip install 'charset-normalizer'" in msg and "spot_open.obj" in msg


def test_numpy_scalars_are_numbers_and_strings_are_not():
    assert frepd.Material(youngs_modulus=np.float32(1e5), poisson_ratio=np.float64(0.3)).lame[0] > 0
    with pytest.raises(FrepdInputError, match="youngs_modulus"):
        frepd.Material(youngs_modulus="1e5")
    with pytest.raises(FrepdInputError, match="poisson_ratio"):
        frepd.Material(youngs_modulus=1e5, poisson_ratio=True)


@pytest.mark.parametrize("offset, match", [
    (-0.01, "contact_offset must be finite and >= 0"), (float("nan"), "contact_offset must be finite"),
    (np.r_[np.zeros(26), -1.0], "at vertex 26"), (np.zeros(5), "27 \\(one per vertex\\)"),
    ("thick", "a number of metres"), ("0.01", "a number of metres"), (True, "a number of metres"),
])
def test_bad_contact_offsets_are_named(offset, match):
    rest, tets = box_tets(2)
    builder = frepd.ModelBuilder()
    with pytest.raises(FrepdInputError, match=match) as e:
        builder.add_solid(rest, tets, SOFT, name="box", contact_offset=offset)
    assert one_sentence(e).startswith("box contact_offset")
    assert builder.particle_count == 0  # the refused body is not left behind


def test_one_image_size_limit_with_one_message(tmp_path):
    """The renderer, the scene file and the command line refuse the same image sides with the
    same words, and accept MAX_IMAGE_SIDE."""
    from typer.testing import CliRunner

    from frepd.cli import app
    from frepd.render.output import IMAGE_SIDE_RULE, MAX_IMAGE_SIDE, check_image_size
    from frepd.render.renderer import PatchRenderer
    from frepd.scene.loader import load_scene

    too_big = MAX_IMAGE_SIDE + 1
    with pytest.raises(FrepdInputError, match=IMAGE_SIDE_RULE):
        PatchRenderer([], ground=0.0).render(too_big, 8)
    with pytest.raises(FrepdInputError, match=IMAGE_SIDE_RULE):
        load_scene("sheet-drape", {"render.height": too_big})
    paper = Path(frepd.__file__).parent / "data" / "paper_test3.frep"
    result = CliRunner().invoke(app, ["render", str(paper), "-o", str(tmp_path / "x.png"), "--width", str(too_big)])
    assert result.exit_code != 0 and IMAGE_SIDE_RULE in result.output
    assert check_image_size(MAX_IMAGE_SIDE, 1) == (MAX_IMAGE_SIDE, 1)
    assert load_scene("sheet-drape", {"render.width": MAX_IMAGE_SIDE}).render.width == MAX_IMAGE_SIDE


def test_scene_and_sweep_files_that_are_not_utf8_are_named_in_words(tmp_path):
    from frepd.scene.loader import load_scene
    from frepd.sweep.spec import load_sweep

    bad = tmp_path / "latin1.toml"
    bad.write_bytes('scene = "caf\xe9"\n'.encode("latin-1"))
    for load in (load_scene, load_sweep):
        with pytest.raises(FrepdInputError, match=r"is not UTF-8 text \(byte 0xe9 at offset 12\)") as e:
            load(bad)
        assert "latin1.toml" in one_sentence(e)


def test_unwritable_output_paths_give_the_real_reason(tmp_path, monkeypatch):
    """A kernel file system, a file where a folder should be, a read-only file system and a
    folder without write permission are each named for what they are."""
    import errno
    import os
    import tempfile

    from frepd.io import atomic

    cases = [(tmp_path / "a_file" / "x.png", "is a file, so nothing can be written under it")]
    (tmp_path / "a_file").write_text("")
    if os.path.isdir("/proc/self"):
        cases.append((Path("/proc/x.png"), "/proc is on the kernel's proc file system, which takes no files"))
    for path, words in cases:
        with pytest.raises(FrepdInputError, match=words):
            atomic.check_output_path(path)
    folder = tmp_path / "out"
    folder.mkdir()
    for code, words in ((errno.EROFS, "is on a read-only file system"),
                        (errno.EACCES, "there is no permission to write in the folder")):
        def refuse(*args, code=code, **kwargs):
            raise OSError(code, os.strerror(code))

        monkeypatch.setattr(tempfile, "TemporaryFile", refuse)
        with pytest.raises(FrepdInputError, match=words) as e:
            atomic.check_output_path(folder / "x.png")
        assert str(folder) in one_sentence(e) and "No such file" not in str(e.value)
