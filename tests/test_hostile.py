"""Hostile inputs: every file of tests/data/hostile/ is refused with its cause in one sentence
(or loads, where the manifest says so), through the API and the command line, leaving nothing
behind; a crashing mesher does not take the process down."""

import json
import os
import subprocess
import sys
import tomllib
import warnings

import numpy as np
import pytest
import trimesh
from conftest import DATA, in_words, require_extra
from typer.testing import CliRunner

from frepd.bench import extremes
from frepd.bench.reliability import DRIFT_LIMIT_M, ENERGY_GROWTH_LIMIT, soak
from frepd.cli import app
from frepd.errors import FrepdInputError
from frepd.io.frep_format import load_frep
from frepd.io.meshes import load_solid, load_surface, load_tet_mesh, run_mesher

HOSTILE = DATA / "hostile"
CASES = tomllib.loads((HOSTILE / "expected.toml").read_text())["case"]
LOADERS = {"surface": load_surface, "solid": load_solid, "tet": load_tet_mesh, "frep": load_frep}
REFUSED = [c for c in CASES if not c.get("loads")]
runner = CliRunner()


def one_sentence(message: str) -> str:
    """``message``, asserted to be one sentence in words (no Python exception class names)."""
    assert "\n" not in message and len(message) < 400, message
    return in_words(message)


def test_every_corpus_file_has_exactly_one_expectation():
    files = sorted(p.name for p in HOSTILE.iterdir() if p.name != "expected.toml")
    assert sorted(c["file"] for c in CASES) == files
    assert all(c["as"] in LOADERS and ("expect" in c) != bool(c.get("loads")) for c in CASES)


@pytest.mark.parametrize("case", REFUSED, ids=[c["file"] for c in REFUSED])
def test_hostile_file_is_refused_with_its_cause(case):
    with pytest.raises(FrepdInputError) as err:
        LOADERS[case["as"]](HOSTILE / case["file"])
    message = one_sentence(str(err.value))
    assert case["expect"] in message
    assert case["file"] in message  # the file is named


@pytest.mark.parametrize("case", [c for c in CASES if c.get("loads")], ids=lambda c: c["file"])
def test_valid_or_repairable_file_loads(case):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        LOADERS[case["as"]](HOSTILE / case["file"])
    messages = [str(w.message) for w in caught]
    if "warns" in case:
        assert any(case["warns"] in m for m in messages), messages


def test_rewound_tets_are_positive_and_keep_their_volume():
    with pytest.warns(UserWarning, match="re-wound"):
        V, T = load_tet_mesh(HOSTILE / "one_inverted_tet.vtk")
    det = np.linalg.det(np.stack([V[T[:, k]] - V[T[:, 0]] for k in (1, 2, 3)], axis=2))
    assert np.all(det > 0) and abs(det.sum() / 6 - 1.0) < 1e-12  # the unit box


def _cli_args(case, out_dir):
    path = str(HOSTILE / case["file"])
    if case["as"] == "frep":
        return ["export", path, "-o", str(out_dir / "out.obj")]
    return ["make", path, "-o", str(out_dir / "out.frep")] + (["--shell"] if case["as"] == "surface" else [])


@pytest.mark.parametrize("case", REFUSED, ids=[c["file"] for c in REFUSED])
def test_cli_refuses_hostile_file_in_one_line_and_leaves_nothing(case, tmp_path):
    out_dir = tmp_path / "out"
    result = runner.invoke(app, _cli_args(case, out_dir))
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output and isinstance(result.exception, SystemExit)
    assert case["expect"] in in_words(" ".join(result.output.split()))
    assert not out_dir.exists() or not any(out_dir.iterdir())


def test_crashing_tetgen_is_contained_in_a_child_process(tmp_path, monkeypatch):
    """Two overlapping spheres abort TetGen (malloc(): invalid size); the process survives, the
    error names the crash, and TetGen's _skipped.* files stay out of the working folder."""
    require_extra("tetgen")
    monkeypatch.chdir(tmp_path)
    V, F = load_surface(HOSTILE / "overlapping_spheres.obj")
    with pytest.raises(FrepdInputError, match="TetGen crashed") as err:
        run_mesher("tetgen", V, F, False, "spheres")
    assert "--mesher ftetwild" in one_sentence(str(err.value))
    box = trimesh.creation.box((1.0, 2.0, 3.0))  # the interpreter and the mesher carry on
    nodes, tets = run_mesher("tetgen", np.asarray(box.vertices), np.asarray(box.faces), False, "box")
    volume = np.linalg.det(np.stack([nodes[tets[:, k]] - nodes[tets[:, 0]] for k in (1, 2, 3)], axis=2)).sum() / 6
    assert abs(abs(volume) - 6.0) < 1e-9
    assert list(tmp_path.iterdir()) == []


def test_self_intersecting_solid_exits_2_from_a_separate_interpreter(tmp_path):
    """The whole command in its own interpreter: exit code 2, one line, no core dump, no leftovers."""
    require_extra("tetgen")
    done = subprocess.run([sys.executable, "-c", "from frepd.cli import app; app()", "make",
                           str(HOSTILE / "overlapping_spheres.obj"), "-o", "spheres.frep"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert "intersects itself" in done.stderr and "Traceback" not in done.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_ftetwild_meshes_the_overlapping_cubes_as_their_union(tmp_path):
    """fTetWild resolves the self-intersection: the tet mesh fills the union of the two unit
    cubes offset by (0.5, 0.4, 0.3), volume 2 - 0.5·0.6·0.7 = 1.79 m³."""
    require_extra("wildmeshing")
    out = tmp_path / "cubes.frep"
    result = runner.invoke(app, ["make", str(HOSTILE / "overlapping_cubes.obj"), "--mesher", "ftetwild",
                                 "--per-patch", "0", "-o", str(out)])
    assert result.exit_code == 0, result.output
    obj, _, _ = load_frep(out)
    V, T = obj.vertices, obj.tets
    volume = np.linalg.det(np.stack([V[T[:, k]] - V[T[:, 0]] for k in (1, 2, 3)], axis=2)).sum() / 6
    assert abs(volume - 1.79) < 0.02 * 1.79
    assert [p.name for p in tmp_path.iterdir()] == ["cubes.frep"]


def test_reliability_report_counts_the_corpus(tmp_path):
    """`frepd bench reliability` re-runs the corpus: every file as expected, counted per kind on the page."""
    out, page = tmp_path / "r.json", tmp_path / "r.md"
    result = runner.invoke(app, ["bench", "reliability", "--no-resume", "--no-extremes", "--corpus", str(HOSTILE),
                                 "--json", str(out), "--markdown", str(page)])
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert report["hostile"]["passed"] and len(report["hostile"]["cases"]) == len(CASES)
    assert report["grid"] is None
    text = page.read_text()
    kinds = {c["kind"] for c in CASES}
    assert all(f"| {kind} | " in text for kind in kinds)
    assert "Not run for this page (`--no-extremes`)" in text


def test_reliability_report_puts_given_grid_rows_on_the_page(tmp_path):
    """`--grid FILE.json` reports rows of frepd.bench.extremes.measure (a list, or an earlier report)
    instead of running the grid: a 1 MPa box dropped for 0.1 s with the direct solver is one row of
    the page; rows of another shape are refused in one line."""
    row = extremes.measure(extremes.box(1e6), "direct", 1 / 60, duration_s=0.1)
    assert row["finite"] and row["energy_bounded"] and row["inverted_tets"] == 0
    rows, bad = tmp_path / "rows.json", tmp_path / "bad.json"
    rows.write_text(json.dumps([row]))
    bad.write_text(json.dumps([{"E (Pa)": 1e6}]))
    out, page = tmp_path / "r.json", tmp_path / "r.md"
    result = runner.invoke(app, ["bench", "reliability", "--no-resume", "--grid", str(rows), "--corpus", str(HOSTILE),
                                 "--json", str(out), "--markdown", str(page)])
    assert result.exit_code == 0, result.output
    assert json.loads(out.read_text())["grid_summary"]["cases"] == 1
    unconverged = row["unconverged_steps"]
    assert (f"| 1e+06 | 1/60 | box | drop | direct | float32 | yes | 0 of 6 | {unconverged} | yes | 0 | "
            f"{row['height_ratio']:.4g} |") in page.read_text()
    assert "*Not bounded*: none." in page.read_text()
    again = runner.invoke(app, ["bench", "reliability", "--no-resume", "--grid", str(out), "--corpus", str(HOSTILE),
                                "--json", str(tmp_path / "again.json")])  # an earlier report's rows
    assert again.exit_code == 0 and json.loads((tmp_path / "again.json").read_text())["grid"] == [row], again.output
    refused = runner.invoke(app, ["bench", "reliability", "--no-resume", "--grid", str(bad), "--json",
                                  str(tmp_path / "b.json")])
    assert refused.exit_code == 2 and "missing E_pa" in " ".join(refused.output.split()), refused.output
    assert not (tmp_path / "b.json").exists()


@pytest.mark.slow
def test_spot_drop_soak_stays_finite_bounded_and_at_rest():
    """The soak of issue 10: PD steps of the bundled spot-drop scene on the CPU; no NaN, the energy
    never rises above its start, the cow comes to rest (no vertex moving more than 0.1 mm for 1 s,
    not before 5 s) and from then on drifts less than 1 mm. 1500 steps (25 s simulated, ~2 min:
    at rest from ~11 s, 14 s of drift) in every run; FREPD_SOAK_STEPS=10000 gives the full soak
    (~17 min; `frepd bench soak` writes the same record as JSON)."""
    steps = int(os.environ.get("FREPD_SOAK_STEPS", "1500"))
    record = soak("spot-drop", steps=steps, overrides={"output.video": False}, device="cpu", settle_s=5.0)
    assert record["failure"] is None and record["first_nan_frame"] is None
    assert record["steps"] == steps
    assert record["energy_growth"] <= ENERGY_GROWTH_LIMIT
    assert record["rest_s"] is not None and record["rest_s"] >= 5.0
    assert record["drift_m"] < DRIFT_LIMIT_M
