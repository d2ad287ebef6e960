"""bench frames / scale / peers write their documented JSON at tiny sizes and refuse bad
arguments with one line (exit 2); vertex reordering changes nothing a user sees. No timings."""

import json
import sys

import meshio
import numpy as np
import pytest
from conftest import box_tets, require_extra
from typer.testing import CliRunner

from frepd.bench.scale import box_mesh, bytes_per_iteration
from frepd.cli import app
from frepd.physics.builder import ModelBuilder
from frepd.physics.materials import Material
from frepd.reorder import inverse_permutation, morton_codes, reorder_mesh
from frepd.solvers.pd import PDSolver

runner = CliRunner()


def _invoke(args):
    result = runner.invoke(app, args)
    return result, result.output


@pytest.mark.slow
def test_bench_scale_json(tmp_path):
    out, plot = tmp_path / "scale.json", tmp_path / "scale.png"
    result, output = _invoke(["bench", "scale", "--max-tets", "1296", "--iterations", "2", "--repeats", "1",
                              "--orders", "rcm", "--tune-max-tets", "1296",
                              "--json", str(out), "--plot", str(plot)])
    assert result.exit_code == 0, output
    doc = json.loads(out.read_text())
    assert {"device", "machine", "frepd", "warp", "copy_bandwidth_GB_per_s", "rows", "iterations"} <= doc.keys()
    assert doc["copy_bandwidth_GB_per_s"] > 0
    assert len(doc["rows"]) == 2  # one box (shuffled, then RCM-ordered) × 2 materials
    for row in doc["rows"]:
        assert row["tets"] == 1296 and row["vertices"] == 7**3
        assert row["constraints"] == (1296 if row["material"] == "strain" else 2 * 1296)
        assert row["ms_per_iteration"] > 0 and row["ns_per_tet_iteration"] > 0 and row["tuning_ms"] > 0
        assert row["cpu_ns_per_tet_iteration"] > 0 and row["min_ms_per_iteration"] <= row["ms_per_iteration"]
        assert 0 < row["local_fraction"] < 1
        assert row["bytes_per_iteration"] > 0 and 0 < row["roofline_fraction"]
        if row["material"] == "E/nu":
            assert row["local_kernels"]["fused_ms"] > 0 and row["local_kernels"]["separate_ms"] > 0
            assert row["bytes_per_iteration_fused"] < row["bytes_per_iteration"]
    assert plot.stat().st_size > 5000


def test_bytes_per_iteration_counts_the_layout():
    X, T = box_tets(2)
    builder = ModelBuilder(gravity=(0, 0, 0))
    builder.add_solid(X, T, Material(stiffness=1e5))
    model = builder.finalize(precision="float32")
    n, m = model.particle_count, len(T)
    # per tet: tets 16 + Dm⁻¹ 36 + weight 4 + limits 8 + 4 slots 48 + energy 4; the step's start
    # and the iterate (the move from it) read once
    local = m * 116 + n * 24
    # per vertex: q, s 24 + mass 4 + pinned, contact state, incidence offset 12 + diagonal 4 +
    # Jacobi increment 12 + energy, residual 8; per slot: index 4 + force 12
    residual = n * (24 + 4 + 12 + 4 + 12 + 8) + 4 * m * 16
    check = m * 4 + 2 * n * 4 + 2 * n * 12
    assert bytes_per_iteration(model) == local + residual + check + 4 * n * 12
    assert bytes_per_iteration(model, check_every=8) == local + residual + check / 8 + 4 * n * 12


def test_bench_frames_json(tmp_path):
    out = tmp_path / "frames.json"
    result, output = _invoke(["bench", "frames", "--tests", "3", "--frames", "1", "--warmup", "1",
                              "--json", str(out)])
    assert result.exit_code == 0, output
    doc = json.loads(out.read_text())
    assert {"device", "machine", "frepd", "warp", "frames", "warmup", "iterations", "rows"} <= doc.keys()
    (row,) = doc["rows"]
    assert row["test"] == 3 and row["patches"] == 200 and row["perturbations"] == 664
    assert row["iterations"] == 64 and row["particles"] == 121 and row["pinned"] == 11
    assert row["surface_patch_gap_m"] < 0.02 * row["size_m"]  # the surface follows the particles
    assert row["constraints"] == sum(row["constraint_kinds"].values()) > 0
    for key in ("simulation_ms", "tessellation_ms", "render_ms", "tuning_ms", "first_frame_ms", "simulation_cpu_ms",
                "tessellation_cpu_ms", "render_cpu_ms"):
        assert row[key] > 0
    assert row["total_ms"] == pytest.approx(row["simulation_ms"] + row["tessellation_ms"] + row["render_ms"])
    assert row["fps"] == pytest.approx(1e3 / row["total_ms"])
    assert row["finite"] and row["lowest_point_m"] < 0  # it hangs from its pinned edge under gravity


@pytest.fixture()
def box_file(tmp_path):
    X, T = box_tets(2)
    path = tmp_path / "box.vtk"
    meshio.write(path, meshio.Mesh(X, [("tetra", T)]))
    return path


def test_bench_iteration_json(tmp_path, box_file):
    out = tmp_path / "iteration.json"
    result, output = _invoke(["bench", "iteration", "--mesh", str(box_file), "--iterations", "16", "--repeats", "2",
                              "--json", str(out)])
    assert result.exit_code == 0, output
    doc = json.loads(out.read_text())
    assert doc["tets"] == 48 and doc["clock"] == "process CPU" and {"machine", "frepd", "warp"} <= doc.keys()
    rows = {(r["check_every"], r["coarse"]): r for r in doc["rows"]}
    assert set(rows) == {(8, True), (8, False), (1, True), (1, False)}
    for r in rows.values():
        assert r["iterations_used"] == [16, 16]  # each timed step ran its iterations
        assert 0 < r["ms_per_iteration"] <= r["median_ms_per_iteration"]
        assert r["us_per_tet_iteration"] == pytest.approx(1e3 * r["ms_per_iteration"] / 48)
    assert "µs per tet-iteration" in output


@pytest.mark.slow
def test_bench_peers_json(tmp_path, box_file):
    require_extra("newton")
    out, plot = tmp_path / "peers.json", tmp_path / "peers.png"
    result, output = _invoke(["bench", "peers", "--mesh", str(box_file), "--iterations", "8",
                              "--reference-factor", "8", "--json", str(out), "--plot", str(plot)])
    assert result.exit_code == 0, output
    doc = json.loads(out.read_text())
    assert {"mesh", "tets", "device", "frepd", "warp", "newton", "lame_mu", "lame_lambda", "solvers"} <= doc.keys()
    assert doc["tets"] == 48 and doc["vertices"] == 27
    assert set(doc["solvers"]) == {"frepd:direct", "frepd:chebyshev", "frepd:direct+anderson",
                                   "frepd:chebyshev+anderson", "newton:vbd", "newton:xpbd"}
    for name, run in doc["solvers"].items():
        assert run["ms_per_iteration"] > 0 and run["cpu_ms_per_iteration"] > 0, name
        assert set(run["iterations_to"]) == {"1e-2", "1e-3"}
        errors = [run["errors"][k] for k in sorted(run["errors"], key=int)]
        assert errors[-1] < errors[0] <= 1.0 + 1e-6, name  # every solver moves towards its own x*
        for tol, k in run["iterations_to"].items():  # a timed step of exactly k iterations
            assert (run["ms_to"][tol] is None) == (k is None) == (run["cpu_ms_to"][tol] is None), (name, tol)
            if k is not None:
                assert run["ms_to"][tol] > 0 and run["cpu_ms_to"][tol] > 0, (name, tol)
                if name.endswith("+anderson"):
                    counts = run["anderson_iterates_to"][tol]
                    assert 0 < counts["accepted"] + counts["rejected"] <= k, (name, tol)
    vbd = doc["solvers"]["newton:vbd"]
    k = vbd["iterations_to"]["1e-2"]  # VBD converges fastest per iteration on this tiny box
    assert k is not None and vbd["errors"][str(k)] < 1e-2 <= vbd["errors"][str(k - 1)]
    assert plot.stat().st_size > 5000


def test_bench_peers_without_newton_says_how_to_install(tmp_path, box_file, monkeypatch):
    monkeypatch.setitem(sys.modules, "newton", None)  # import newton raises ImportError
    result, output = _invoke(["bench", "peers", "--mesh", str(box_file), "--json", str(tmp_path / "p.json")])
    assert result.exit_code == 2
    assert "peers extra" in output and "pip install newton" in output and "Traceback" not in output
    assert not (tmp_path / "p.json").exists()


def test_every_bench_prints_its_numbers_without_json(box_file):
    """--json is optional on every bench command; without it the numbers are printed and no file
    is written."""
    import typer

    bench = typer.main.get_command(app).commands["bench"]
    for name, command in bench.commands.items():
        (option,) = [p for p in command.params if "--json" in p.opts]
        assert not option.required, f"bench {name} requires --json"
    result, output = _invoke(["bench", "iteration", "--mesh", str(box_file), "--iterations", "4", "--repeats", "1"])
    assert result.exit_code == 0, output
    assert "µs per tet-iteration" in output and "wrote" not in output
    assert list(box_file.parent.iterdir()) == [box_file]


@pytest.mark.parametrize("args, words", [
    (["scale", "--orders", "zigzag"], "unknown order 'zigzag'"),
    (["scale", "--materials", "rubber"], "unknown material 'rubber'"),
    (["scale", "--max-tets", "10"], "--max-tets must be at least"),
    (["scale", "--json", "{tmp}/out.txt"], "unsupported file type"),
    (["scale", "--device", "tpu"], "device 'tpu' is not a device name"),
    (["frames", "--tests", "4"], "paper test 4 does not exist"),
    (["frames", "--tests", "one"], "--tests must be comma-separated numbers"),
    (["frames", "--frames", "0"], "--frames and --warmup must be at least 1"),
    (["peers", "--mesh", "{tmp}/missing.vtk"], "missing.vtk"),
    (["peers", "--mesh", "{tmp}/box.vtk", "--solvers", "frepd:magic"], "unknown solver 'frepd:magic'"),
    (["peers", "--mesh", "{tmp}/box.vtk", "--poisson-ratio", "0.5"], "--poisson-ratio in (-1, 0.5)"),
])
def test_bad_arguments_exit_2_with_one_line(tmp_path, box_file, args, words):
    args = [a.replace("{tmp}", str(box_file.parent)) for a in args]
    if "--json" not in args:
        args += ["--json", str(tmp_path / "out.json")]
    result, output = _invoke(["bench", *args])
    assert result.exit_code == 2, output
    assert words in " ".join(output.split()) and "Traceback" not in output
    assert not (tmp_path / "out.json").exists()


def test_box_mesh_matches_the_reference_box():
    X, T = box_mesh(3)
    Xr, Tr = box_tets(3)
    np.testing.assert_allclose(X, Xr)
    assert np.array_equal(T, Tr)


def test_morton_codes_interleave_bits():
    rng = np.random.default_rng(0)
    points = rng.random((50, 3))
    codes = morton_codes(points)
    lo, hi = points.min(0), points.max(0)
    cells = np.clip(((points - lo) * ((2**21 - 1) / (hi - lo))).astype(np.int64), 0, 2**21 - 1)
    for code, cell in zip(codes, cells, strict=True):
        expected = sum(((int(cell[axis]) >> bit) & 1) << (3 * bit + axis) for bit in range(21) for axis in range(3))
        assert int(code) == expected


@pytest.mark.parametrize("method", ["morton", "rcm"])
def test_reordered_mesh_is_the_same_mesh_with_better_locality(method):
    X, T = box_tets(4)
    rng = np.random.default_rng(1)
    perm = rng.permutation(len(X))
    Xs, Ts = X[perm], inverse_permutation(perm)[T]
    Xn, Tn, order, element_order = reorder_mesh(Xs, Ts, method)
    assert sorted(order.tolist()) == list(range(len(X)))
    np.testing.assert_array_equal(Xn, Xs[order])
    np.testing.assert_array_equal(order[Tn], Ts[element_order])  # same elements, same vertex sequence
    spread = lambda tets: np.mean(tets.max(1) - tets.min(1))  # noqa: E731
    assert spread(Tn) < 0.5 * spread(Ts)


def test_reordering_changes_no_result():
    """A float64 solve on the reordered mesh, mapped back, equals the solve on the original."""
    X, T = box_tets(3)
    X = X * np.array([1.3, 1.0, 1.0])
    material = Material(youngs_modulus=1e5, poisson_ratio=0.3)
    results = []
    for reorder in (False, True):
        Xm, Tm, order = X, T, np.arange(len(X))
        if reorder:
            Xm, Tm, order, _ = reorder_mesh(X, T, "morton")
        builder = ModelBuilder(gravity=(0.0, -9.81, 0.0))
        builder.add_solid(Xm, Tm, material)
        builder.pin(np.flatnonzero(Xm[:, 1] > 0.49))
        model = builder.finalize(precision="float64")
        solver = PDSolver(model, "direct", iterations=30)
        a, b = model.state(), model.state()
        for _ in range(3):
            solver.step(a, b, None, 1 / 60)
            a, b = b, a
        results.append(a.positions()[inverse_permutation(order)])
    assert np.abs(results[0] - X).max() > 1e-3  # it moved
    np.testing.assert_allclose(results[1], results[0], rtol=0, atol=1e-10)


def test_vertex_order_of_mixed_elements_and_unknown_method():
    from frepd.errors import FrepdInputError
    from frepd.reorder import vertex_order

    X, T = box_tets(2)
    triangles = np.array([[0, 1, 2], [24, 25, 26]])
    order = vertex_order(X, [T, triangles], "rcm")
    assert sorted(order.tolist()) == list(range(len(X)))
    with pytest.raises(FrepdInputError, match="unknown vertex order 'hilbert'"):
        vertex_order(X, [T], "hilbert")


@pytest.mark.parametrize("name, tables", [
    ("bench_frames_cpu.json", "frames_tables"), ("bench_scale_cpu.json", "scale_table"),
    ("bench_scale_1m_cpu.json", "scale_table"), ("bench_peers_spot_cpu.json", "peers_table"),
    ("bench_peers_anderson_float64_spot_cpu.json", "peers_table"), ("convergence_spot_cpu.json", "convergence_tables"),
])
def test_bench_tables_fit_100_columns(name, tables):
    """The tables of the recorded results in docs/results fit 100 columns with every header and
    value whole (Rich cuts what does not fit with '…'), under a title that is a sentence."""
    from pathlib import Path

    from rich.console import Console

    from frepd.cli import bench_convergence, bench_performance

    result = json.loads((Path(__file__).resolve().parents[1] / "docs" / "results" / name).read_text())
    build = getattr(bench_performance, tables, None) or getattr(bench_convergence, tables)
    built = build(result, "spot_tets.vtk") if tables == "convergence_tables" else build(result)
    console = Console(width=100, record=True)
    for table in built if isinstance(built, tuple | list) else [built]:
        assert str(table.title).endswith(".")
        console.print(table)
    text = console.export_text()
    assert "…" not in text, text
    assert max(len(line.rstrip()) for line in text.splitlines()) <= 100
