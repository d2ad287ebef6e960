"""Sweeps: the sweep file's expansion and validation (no Ray), the results table and report, and
the Ray orchestration on a local Ray with 2 CPUs (failure recorded, resume, Ctrl-C)."""

import json
import pickle
import shutil
import sys
import tempfile

import numpy as np
import pytest
from typer.testing import CliRunner

from frepd.cli import app
from frepd.errors import FrepdInputError
from frepd.sweep import results
from frepd.sweep.results import make_row, read_results, write_results
from frepd.sweep.spec import expand, load_sweep, parse_sweep, variant_id

cli = CliRunner()


def test_product_times_zip_with_set():
    spec = parse_sweep({"scene": "beam-twist", "set": {"simulation.frames": 3},
                        "product": {"objects.0.material.youngs_modulus": [1e4, 1e5], "solver.iterations": [16, 64]},
                        "zip": {"solver.rho": [0.5, 0.9], "solver.method": ["chebyshev", "jacobi"]}})
    variants = expand(spec)
    assert len(variants) == 2 * 2 * 2
    combos = [(v.overrides["objects.0.material.youngs_modulus"], v.overrides["solver.iterations"],
               v.overrides["solver.rho"], v.overrides["solver.method"]) for v in variants]
    expected = [(e, k, r, m) for e in (1e4, 1e5) for k in (16, 64) for r, m in ((0.5, "chebyshev"), (0.9, "jacobi"))]
    assert combos == expected  # product outer (file order), zip rows inner, zipped values stay paired
    assert all(v.overrides["simulation.frames"] == 3 for v in variants)
    assert [v.index for v in variants] == list(range(8))
    assert len({v.id for v in variants}) == 8


def test_variant_identity_is_stable_and_ignores_key_order():
    a = variant_id("beam-twist", {"solver.iterations": 16, "simulation.frames": 3})
    assert a == variant_id("beam-twist", {"simulation.frames": 3, "solver.iterations": 16})
    assert a != variant_id("beam-twist", {"simulation.frames": 3, "solver.iterations": 17})
    assert a != variant_id("spot-drop", {"simulation.frames": 3, "solver.iterations": 16})
    assert a == "bcd56bed38c8"  # the same on every machine and in every Python session (SHA-256)


def test_bare_dotted_keys_equal_quoted_ones_and_no_tables_give_one_variant(tmp_path):
    quoted = tmp_path / "quoted.toml"
    quoted.write_text('scene = "s"\n[set]\n"simulation.frames" = 3\n[product]\n"solver.iterations" = [8, 16]\n')
    bare = tmp_path / "bare.toml"
    bare.write_text('scene = "s"\n[set]\nsimulation.frames = 3\n[product]\nsolver.iterations = [8, 16]\n')
    assert [v.id for v in expand(load_sweep(quoted))] == [v.id for v in expand(load_sweep(bare))]
    single = expand(parse_sweep({"scene": "s", "set": {"simulation.frames": 3}}))
    assert len(single) == 1 and single[0].overrides == {"simulation.frames": 3}


@pytest.mark.parametrize("text, message", [
    ('scene = "s"\n[prodct]\n"a.b" = [1]', "unknown key 'prodct'; did you mean 'product'?"),
    ('scene = "s"\n[keep]\nvidoe = false', "unknown key 'keep.vidoe'; did you mean 'video'?"),
    ('[set]\n"a" = 1', "key 'scene' is missing"),
    ('scene = "s"\n[zip]\n"a" = [1, 2]\n"b" = [1]', "[zip] lists must have the same length ('a' has 2, 'b' has 1)"),
    ('scene = "s"\n[product]\n"a" = []', "'a' has an empty list"),
    ('scene = "s"\n[product]\n"a" = [1, "x"]', "'a' mixes number and text values"),
    ('scene = "s"\n[product]\n"a" = [1, 1]', "'a' repeats a value"),
    ('scene = "s"\n[product]\n"a" = 3', "key 'product.a': Input should be a valid list"),
    ('scene = "s"\n[product]\n"a..b" = [1]', "'a..b' is not a dotted scene key path"),
    ('scene = "s"\n[set]\n"a" = 1\n[product]\n"a" = [1, 2]', "'a' is in both [set] and [product]"),
    ('scene = "s"\n[zip]\n"a" = [1, 1]\n"b" = [2, 2]', "variant(s) repeat another one"),
    ('scene = "s"\n[keep]\nvideo = "maybe"', "key 'keep.video': Input should be a valid boolean"),
    ('scene = "s"\n[product]\n"a" = [1979-05-27, 1980-01-01]', "'a' holds a date or time"),
    ('scene = "missing.toml"', "key 'scene': the scene file"),
    ('scene = = "s"', "not valid TOML"),
])
def test_sweep_file_errors_name_the_file_and_the_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(FrepdInputError) as err:
        spec = load_sweep(path)
        expand(spec)
        spec.scene_source()
    assert str(err.value).startswith(str(path)) and message in str(err.value), str(err.value)


def test_scene_reference_is_a_bundled_name_or_a_path_next_to_the_sweep_file(tmp_path):
    (tmp_path / "scenes").mkdir()
    (tmp_path / "scenes" / "mine.toml").write_text("")
    sweep = tmp_path / "sweep.toml"
    sweep.write_text('scene = "scenes/mine.toml"')
    assert load_sweep(sweep).scene_source() == (tmp_path / "scenes" / "mine.toml").resolve()
    sweep.write_text('scene = "beam-twist"')
    assert load_sweep(sweep).scene_source() == "beam-twist"


def _rows():
    rows = []
    for e in (1e4, 1e5):
        for k in (8, 16):
            ok = (e, k) != (1e5, 8)
            summary = {"status": "finished", "reason": None, "frames": 3, "mean_sim_ms_per_frame": 2.0 * k,
                       "mean_iterations": float(k), "final_energy": e / 1e4} if ok else \
                {"status": "failed", "reason": "step 2 diverged"}
            rows.append(make_row(variant_id("s", {"e": e, "k": k}), {"simulation.frames": 3,
                                 "objects.0.material.youngs_modulus": e, "solver.iterations": k,
                                 "simulation.gravity": [0, -9.81, 0]}, summary, "runs/x"))
    return rows


@pytest.mark.parametrize("pyarrow", [True, False])
def test_results_table_round_trip(tmp_path, monkeypatch, pyarrow):
    monkeypatch.setattr(results, "have_pyarrow", lambda: pyarrow)
    rows = _rows()
    path = write_results(tmp_path, rows)
    assert path.name == ("results.parquet" if pyarrow else "results.csv")
    back = read_results(tmp_path)
    assert [r["variant"] for r in back] == [r["variant"] for r in rows]
    assert list(back[0]) == ["variant", "status", "reason", "simulation.frames", "objects.0.material.youngs_modulus",
                             "solver.iterations", "simulation.gravity", *results.FIGURES, "run_dir"]
    assert [r["status"] for r in back] == ["finished", "finished", "failed", "finished"]
    assert back[2]["reason"] == "step 2 diverged" and back[2]["final_energy"] is None
    assert json.loads(back[0]["simulation.gravity"]) == [0, -9.81, 0]
    assert [float(r["objects.0.material.youngs_modulus"]) for r in back] == [1e4, 1e4, 1e5, 1e5]


def test_report_plots_figures_against_swept_parameters(tmp_path):
    write_results(tmp_path, _rows())
    result = cli.invoke(app, ["report", str(tmp_path)])
    assert result.exit_code == 0, result.output
    png, page = tmp_path / "report.png", tmp_path / "report.html"
    assert png.stat().st_size > 20_000
    text = page.read_text()
    assert text.count("<tr>") == 1 + 4 and "step 2 diverged" in text
    # only the keys that vary are swept; the constant [set] keys are no table columns
    assert "<th>solver.iterations</th>" in text and "<th>simulation.frames</th>" not in text


def test_report_of_an_empty_folder_is_one_line(tmp_path):
    result = cli.invoke(app, ["report", str(tmp_path)])
    assert result.exit_code == 2 and "holds no sweep results" in result.output and "Traceback" not in result.output


def test_sweep_without_ray_names_the_extra(tmp_path, monkeypatch):
    sweep = tmp_path / "sweep.toml"
    sweep.write_text('scene = "beam-twist"')
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    result = cli.invoke(app, ["sweep", str(sweep), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2 and "pip install 'frepd[cluster]'" in result.output, result.output


def test_scene_and_mesh_files_travel_with_the_work(tmp_path):
    import meshio

    from frepd.scene.objects import box_grid
    from frepd.sweep.variant import SceneWork

    project = tmp_path / "project"
    (project / "meshes").mkdir(parents=True)
    rest, tets = box_grid((2, 2, 2), (0.2, 0.2, 0.2))
    a, b, c, d = (rest[tets[:, i]] for i in range(4))
    flipped = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) < 0
    tets[flipped] = tets[flipped][:, [0, 1, 3, 2]]  # positive volumes, as a mesh file should have them
    meshio.write(project / "meshes" / "box.vtk", meshio.Mesh(rest, [("tetra", tets)]))
    (project / "scene.toml").write_text("""[[objects]]
source = "meshes/box.vtk"
material = { youngs_modulus = 1e5 }
pins = [{ region = { box = [[-0.11, -0.2, -0.2], [-0.09, 0.2, 0.2]] } }]
""")
    (project / "sweep.toml").write_text('scene = "scene.toml"\n[set]\n"simulation.frames" = 2\n'
                                        '[product]\n"solver.iterations" = [4]\n[keep]\nvideo = false\n')
    spec = load_sweep(project / "sweep.toml")
    variants = expand(spec)
    work = pickle.loads(pickle.dumps(SceneWork(spec, variants)))  # what Ray ships to a worker
    shutil.rmtree(project)  # a worker on another machine has none of the files
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    summary = work(variants[0], run_dir, "cpu")
    assert summary["status"] == "finished" and summary["frames"] == 2 and summary["iterations"] == 4
    with np.load(run_dir / "states.npz") as states:
        assert states["frames"].shape == (2, len(rest), 3)


def test_a_sweep_whose_every_variant_is_invalid_stops_before_running(tmp_path):
    from frepd.sweep.variant import SceneWork

    spec = parse_sweep({"scene": "beam-twist", "product": {"objects.0.material.poisson_ratio": [0.5, 0.7]}})
    with pytest.raises(FrepdInputError, match="every variant of the sweep is invalid, e.g.: beam-twist: "
                                              "objects.0.material.poisson_ratio"):
        SceneWork(spec, expand(spec))


@pytest.mark.parametrize("address, message", [("nonsense", "give auto, HOST:PORT or ray://HOST:PORT"),
                                              ("127.0.0.1:{port}", "no Ray head answers there")])
def test_an_unreachable_ray_address_fails_at_once(address, message):
    import socket

    from frepd.sweep.runner import ray_session

    with socket.socket() as probe:  # a port nothing listens on any more
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with pytest.raises(FrepdInputError, match=message), ray_session(address.format(port=port)):
        pass


# -- on a local Ray (2 CPUs) ------------------------------------------------------------------
@pytest.fixture(scope="module")
def local_ray():
    from frepd.sweep.runner import ray_session

    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's socket paths have a length limit
    try:
        with ray_session(num_cpus=2, temp_dir=temp) as ray:
            yield ray
        assert not ray.is_initialized()
    finally:
        shutil.rmtree(temp, ignore_errors=True)


@pytest.mark.slow
def test_orchestration_records_failures_resumes_and_stops_on_ctrl_c(local_ray, tmp_path):
    from frepd.sweep.runner import run_sweep

    def work(variant, run_dir, device):  # a nested function: Ray ships it by value
        k = variant.overrides["k"]
        if k == 3:
            raise ValueError("k = 3 is refused")
        (run_dir / "stats.jsonl").write_text(f'{{"k": {k}}}\n')
        return {"status": "finished", "reason": None, "frames": 3, "mean_sim_ms_per_frame": 1.0 + k,
                "mean_iterations": 2.0 * k, "final_energy": -k, "device": device}

    spec = parse_sweep({"scene": "s", "set": {"simulation.frames": 3}, "product": {"k": [1, 2, 3, 4]}})
    seen = []
    outcome = run_sweep(spec, tmp_path, work, max_parallel=2, progress=lambda *a: seen.append(a))
    assert (outcome.total, outcome.finished, outcome.failed, outcome.skipped) == (4, 3, 1, 0)
    assert not outcome.interrupted and outcome.table == tmp_path / "results.parquet"
    assert max(running for _, running, _, _ in seen) <= 2 and seen[-1] == (4, 0, 1, 4)
    rows = read_results(tmp_path)
    assert [r["k"] for r in rows] == [1, 2, 3, 4]
    assert [r["status"] for r in rows] == ["finished", "finished", "failed", "finished"]
    assert rows[2]["reason"] == "k = 3 is refused" and rows[3]["mean_iterations"] == 8.0
    for row in rows:
        run_dir = tmp_path / row["run_dir"]
        assert json.loads((run_dir / "variant.json").read_text())["overrides"]["k"] == row["k"]
        assert (run_dir / "stats.jsonl").exists() == (row["status"] == "finished")

    stamps = {r["variant"]: (tmp_path / r["run_dir"] / "variant.json").stat().st_mtime_ns for r in rows}
    again = run_sweep(spec, tmp_path, work, max_parallel=2)
    assert (again.finished, again.failed, again.skipped) == (0, 1, 3)
    for row in read_results(tmp_path):  # the finished run directories are untouched, the failed one is retried
        stamp = (tmp_path / row["run_dir"] / "variant.json").stat().st_mtime_ns
        assert (stamp == stamps[row["variant"]]) == (row["status"] == "finished")

    fresh = tmp_path / "interrupted"

    def stop_after_first(done, running, failed, total):
        if done >= 1:
            raise KeyboardInterrupt

    stopped = run_sweep(spec, fresh, work, max_parallel=1, progress=stop_after_first)
    assert stopped.interrupted and stopped.finished == 1
    assert [r["k"] for r in read_results(fresh)] == [1]
    assert sorted(p.name for p in (fresh / "runs").iterdir()) == [expand(spec)[0].id]


SWEEP = """scene = "beam-twist"
[set]
"simulation.frames" = 3
"render.width" = 16
"render.height" = 12
[zip]  # the last variant has an invalid material
"objects.0.material.youngs_modulus" = [2e4, 5e4, 2e4, -1.0]
"solver.iterations" = [4, 4, 8, 8]
[keep]
video = false
"""


@pytest.mark.slow
def test_sweep_command_runs_a_bundled_scene_on_local_ray_and_resumes(local_ray, tmp_path):
    (tmp_path / "sweep.toml").write_text(SWEEP)
    out = tmp_path / "out"
    command = ["sweep", str(tmp_path / "sweep.toml"), "--out", str(out), "--max-parallel", "2", "--device", "cpu"]
    first = cli.invoke(app, command)
    assert first.exit_code == 0, first.output
    assert "4 variants, 3 finished, 1 failed, 0 skipped" in first.output
    rows = read_results(out)
    assert len(rows) == 4
    assert [(r["objects.0.material.youngs_modulus"], r["solver.iterations"]) for r in rows] == \
        [(2e4, 4), (5e4, 4), (2e4, 8), (-1.0, 8)]
    assert [r["status"] for r in rows] == ["finished", "finished", "finished", "failed"]
    assert "objects.0.material.youngs_modulus" in rows[3]["reason"] and "greater than 0" in rows[3]["reason"]
    for row in rows[:3]:
        run_dir = out / row["run_dir"]
        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["frames"] == row["frames"] == 3 and summary["iterations"] == row["solver.iterations"]
        assert row["mean_iterations"] <= row["solver.iterations"] and row["mean_sim_ms_per_frame"] > 0
        assert not (run_dir / "video.mp4").exists() and (run_dir / "states.npz").exists()  # [keep]
        with np.load(run_dir / "states.npz") as states:
            start, end = states["frames"][0], states["frames"][-1]
        held = start[:, 0] < -0.49
        drop = start[~held, 1] - end[~held, 1]
        assert np.abs(end[held] - start[held]).max() < 1e-6  # the pinned end stays
        fall = 9.81 * (1 / 60) ** 2 * 10  # implicit-Euler free fall in the 4 steps after the first frame (m)
        assert 0.5 * fall < drop.max() < 1.5 * fall  # the free end sags (the handle tugs it a little further)
        assert drop.min() < -0.005  # the handle has begun the twist: one side of the free end rises
    again = cli.invoke(app, [*command, "--report"])
    assert again.exit_code == 0, again.output
    assert "4 variants, 0 finished, 1 failed, 3 skipped" in again.output
    assert (out / "report.png").stat().st_size > 20_000


@pytest.mark.slow
def test_cuda_sweep_without_gpus_is_refused(local_ray, tmp_path):
    if local_ray.cluster_resources().get("GPU", 0) >= 1:
        pytest.skip("this Ray has a GPU")
    (tmp_path / "sweep.toml").write_text(SWEEP)
    command = ["sweep", str(tmp_path / "sweep.toml"), "--out", str(tmp_path / "out"), "--device", "cuda"]
    result = cli.invoke(app, command)
    assert result.exit_code == 2 and "the Ray cluster has no GPUs" in result.output, result.output


@pytest.mark.gpu
def test_cuda_sweep_gives_every_task_a_gpu(local_ray, tmp_path):
    (tmp_path / "sweep.toml").write_text('scene = "beam-twist"\n[set]\n"simulation.frames" = 3\n'
                                         '[product]\n"solver.iterations" = [8, 16]\n[keep]\nvideo = false\n')
    out = tmp_path / "out"
    result = cli.invoke(app, ["sweep", str(tmp_path / "sweep.toml"), "--out", str(out), "--device", "cuda"])
    assert result.exit_code == 0 and "2 finished" in result.output, result.output
    for row in read_results(out):
        assert json.loads((out / row["run_dir"] / "summary.json").read_text())["device"].startswith("cuda")
