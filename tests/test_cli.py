"""The command line: the convergence benchmark's JSON and clear errors."""

import json

import meshio
from conftest import box_tets
from typer.testing import CliRunner

from frepd.cli import app

runner = CliRunner()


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
