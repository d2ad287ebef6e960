"""Free-form patch objects: evaluation, heights, frames, tessellation, the .frep format, make, export."""

import json

import numpy as np
import pytest
import trimesh
from conftest import BUNDLED, DATA, box_tets
from reference import free_form, random_rotation
from typer.testing import CliRunner

import frepd
from frepd.cli import app
from frepd.errors import FrepdInputError
from frepd.geometry.field import PatchField
from frepd.geometry.generate import (
    PAPER_TESTS,
    grid_shell,
    object_from_mesh,
    paper_test_object,
    random_perturbations,
    solid_object,
)
from frepd.geometry.tessellate import Tessellator
from frepd.io.frep_format import load_frep, save_frep
from frepd.run import bundled

runner = CliRunner()


@pytest.fixture(scope="module")
def bumpy_grid():
    obj = grid_shell((6, 4), cell_size=0.1)
    obj.perturbations = random_perturbations(obj, per_patch=3, amplitude=0.5, seed=3)
    return obj


def random_points(obj, count, rng, height=0.02):
    patch = rng.integers(0, obj.patch_count, count)
    b = rng.dirichlet((1, 1, 1), count)
    X = np.einsum("kj,kjd->kd", b, obj.vertices[obj.triangles[patch]])
    _, _, n = obj.frames()
    return X + n[patch] * rng.uniform(-height, height, (count, 1)), patch, b


def test_value_and_gradient_match_float64_reference(bumpy_grid):
    rng = np.random.default_rng(0)
    X, patch, _ = random_points(bumpy_grid, 300, rng)
    field = PatchField(bumpy_grid, "cpu", "float64")
    values, grads = field.evaluate(X, patch)
    ref_v, ref_g = free_form(bumpy_grid, X, patch)
    assert np.abs(values - ref_v).max() < 1e-13
    assert np.abs(grads - ref_g).max() < 1e-11
    assert np.count_nonzero(np.abs(ref_v + (X - bumpy_grid.vertices[bumpy_grid.triangles[patch, 0]])
                                   @ np.eye(3)[1]) > 1e-6) > 10  # points inside supports
    # central finite differences of F'
    h = 1e-6
    fd = np.stack([(field.evaluate(X + h * e, patch)[0] - field.evaluate(X - h * e, patch)[0]) / (2 * h)
                   for e in np.eye(3)], axis=1)
    assert np.abs(fd - grads).max() < 1e-6


@pytest.mark.parametrize("precision, tol", [("float64", 1e-10), ("float32", 1e-5)])
def test_height_roots_and_edges(bumpy_grid, precision, tol):
    rng = np.random.default_rng(1)
    _, patch, b = random_points(bumpy_grid, 400, rng)
    P = np.einsum("kj,kjd->kd", b, bumpy_grid.vertices[bumpy_grid.triangles[patch]])
    field = PatchField(bumpy_grid, "cpu", precision)
    h = field.surface_heights(P, patch)
    _, _, n = bumpy_grid.frames()
    residual, _ = free_form(bumpy_grid, P + h[:, None] * n[patch], patch)
    assert np.abs(residual).max() < tol
    assert np.abs(h).max() > 1e-3  # there are bumps
    # on the edges every perturbation vanishes: height 0
    t = rng.uniform(0, 1, (200, 1))
    tri = bumpy_grid.triangles[patch[:200]]
    E = (1 - t) * bumpy_grid.vertices[tri[:, 0]] + t * bumpy_grid.vertices[tri[:, 1]]
    assert np.abs(field.surface_heights(E, patch[:200])).max() < tol


def test_zero_amplitude_tessellates_to_the_base_mesh(bumpy_grid):
    flat = grid_shell((6, 4), cell_size=0.1)
    flat.perturbations = dict(bumpy_grid.perturbations, amplitude=np.zeros(bumpy_grid.perturbation_count))
    V, F, _ = Tessellator(PatchField(flat, "cpu", "float64"), 1).mesh()
    # the same vertices (to rounding of the rest frames, G = Ds Dm⁻¹ = I) and triangles, same winding
    distance = np.linalg.norm(V[:, None] - flat.vertices[None], axis=2)
    to_base = distance.argmin(axis=1)
    assert distance.min(axis=1).max() < 1e-15 and len(set(to_base)) == len(V) == len(flat.vertices)
    assert np.array_equal(to_base[F], flat.triangles)
    V, F, N = Tessellator(PatchField(flat, "cpu", "float64"), 5).mesh()
    assert np.abs(V[:, 1]).max() < 1e-15 and np.allclose(N, [0, 1, 0])
    assert trimesh.Trimesh(V, F).area == pytest.approx(0.6 * 0.4, rel=1e-12)


def test_frames_map_rest_vertices_to_deformed_ones():
    obj = object_from_mesh(bundled("spot_tets.vtk"), "solid")
    field = PatchField(obj, "cpu", "float64")
    rng = np.random.default_rng(2)
    q = obj.vertices @ np.diag([1.3, 0.8, 1.1]) + 0.01 * rng.standard_normal(obj.vertices.shape)
    field.update_frames(q)
    x1, G = field.frames()
    X = obj.vertices[obj.triangles]
    for k in range(3):
        mapped = x1 + np.einsum("pij,pj->pi", G, X[:, k] - X[:, 0])
        assert np.abs(mapped - q[obj.triangles[:, k]]).max() < 1e-12
    apex = x1 + np.einsum("pij,pj->pi", G, obj.vertices[obj.apex] - X[:, 0])
    assert np.abs(apex - q[obj.apex]).max() < 1e-12


@pytest.mark.parametrize("scale", [1.0, 1.5])
def test_shell_frames_are_the_similarity_of_a_rigid_motion(scale):
    """A shell patch's fourth frame vertex sits at centroid + sqrt(2·area)·n, which moves with the
    surface: rotating and scaling the whole shell by s gives every patch G = s R (at rest: I)."""
    obj = grid_shell((3, 2), cell_size=0.1)
    field = PatchField(obj, "cpu", "float64")
    R = random_rotation(np.random.default_rng(4))
    field.update_frames(scale * obj.vertices @ R.T + np.array([0.3, -0.2, 0.5]))
    _, G = field.frames()
    assert np.abs(G - scale * R).max() < 1e-12


def large_deformation(obj, material, steps=8):
    """Stretch, twist and drop the object's base mesh through the PD engine."""
    from frepd.bench.convergence import stretch_and_twist

    builder = frepd.ModelBuilder(gravity=(0, -9.81, 0))
    obj.add_to(builder, material)
    model = builder.finalize("cpu", "float32")
    center = obj.vertices.mean(axis=0)
    scale = np.ptp(obj.vertices, axis=0).max()
    start = stretch_and_twist((obj.vertices - center) / scale) * scale + center
    a, b = model.state(start), model.state()
    solver = frepd.PDSolver(model, "chebyshev", iterations=32)
    for _ in range(steps):
        solver.step(a, b, None, 1 / 60)
        a, b = b, a
    q = a.positions()
    assert np.abs(q - obj.vertices).max() > 0.1 * scale  # really deformed
    return q


@pytest.mark.slow
@pytest.mark.parametrize("path, kind", [(BUNDLED / "spot.obj", "solid"), (BUNDLED / "spot.obj", "shell")])
def test_tessellation_is_watertight_at_rest_and_deformed(path, kind):
    obj = object_from_mesh(path, kind)
    obj.perturbations = random_perturbations(obj, per_patch=1, amplitude=0.5, seed=4)
    tess = Tessellator(PatchField(obj, "cpu", "float32"), 3)
    V, F, _ = tess.mesh()
    assert trimesh.Trimesh(V, F, process=False).is_watertight
    q = large_deformation(obj, frepd.Material(youngs_modulus=5e4, density=500, thickness=0.05))
    V2, F2, N2 = tess.mesh(q)
    deformed = trimesh.Trimesh(V2, F2, process=False)
    assert deformed.is_watertight and np.isfinite(V2).all() and np.isfinite(N2).all()


def test_load_save_load_is_identical(tmp_path, bumpy_grid):
    save_frep(bumpy_grid, tmp_path / "a.frep", material={"youngs_modulus": 1e5})
    a, mat, _ = load_frep(tmp_path / "a.frep")
    save_frep(a, tmp_path / "b.frep", material=mat)
    b, mat_b, _ = load_frep(tmp_path / "b.frep")
    assert (tmp_path / "a.frep").read_text() == (tmp_path / "b.frep").read_text()
    for key in a.perturbations:
        assert np.array_equal(a.perturbations[key], bumpy_grid.perturbations[key])
    assert np.array_equal(b.vertices, bumpy_grid.vertices) and mat_b == {"youngs_modulus": 1e5}


def test_path_referenced_base_mesh_round_trips(tmp_path):
    result = runner.invoke(app, ["make", str(bundled("spot_tets.vtk")), "-o", str(tmp_path / "s.frep"),
                                 "--per-patch", "1", "--seed", "5"])
    assert result.exit_code == 0, result.output
    doc = json.loads((tmp_path / "s.frep").read_text())
    assert doc["base_mesh"]["path"].endswith("spot_tets.vtk")
    obj, _, _ = load_frep(tmp_path / "s.frep")
    save_frep(obj, tmp_path / "sub" / "t.frep", mesh_file=bundled("spot_tets.vtk"))
    again, _, _ = load_frep(tmp_path / "sub" / "t.frep")
    assert all(np.array_equal(obj.perturbations[k], again.perturbations[k]) for k in obj.perturbations)
    assert obj.kind == again.kind == "solid" and obj.perturbation_count == obj.patch_count


@pytest.mark.slow
def test_make_is_seeded_and_refuses_open_solids(tmp_path):
    args = ["make", str(bundled("spot.obj")), "--perturbations", "500", "--seed", "9"]
    for name in ("a", "b"):
        assert runner.invoke(app, [*args, "-o", str(tmp_path / f"{name}.frep")]).exit_code == 0
    assert (tmp_path / "a.frep").read_text() == (tmp_path / "b.frep").read_text()
    obj, _, _ = load_frep(tmp_path / "a.frep")
    assert obj.perturbation_count == 500 and obj.support_margin().min() > 0
    open_surface = DATA / "spot_open.obj"
    result = runner.invoke(app, ["make", str(open_surface), "--solid", "-o", str(tmp_path / "x.frep")])
    assert result.exit_code == 2 and "open" in result.output and "--shell" in result.output
    assert runner.invoke(app, ["make", str(open_surface), "--shell", "-o", str(tmp_path / "x.frep")]).exit_code == 0


# The paper's three test objects, written out here (docs/design.md, "Reference numbers"): (patches, perturbations).
PAPERS_COUNTS = {1: (1200, 3832), 2: (1000, 3484), 3: (200, 664)}


@pytest.mark.parametrize("test", [1, 2, 3])
def test_paper_objects_have_the_papers_counts(test):
    patches, perturbations = PAPERS_COUNTS[test]
    assert PAPER_TESTS[test][:2] == (patches, perturbations)
    obj, _, _ = load_frep(bundled(f"paper_test{test}.frep"))
    assert obj.patch_count == patches and obj.perturbation_count == perturbations
    fresh = paper_test_object(test)
    assert all(np.array_equal(obj.perturbations[k], fresh.perturbations[k]) for k in obj.perturbations)


def write_doc(tmp_path, doc, name="bad.frep"):
    path = tmp_path / name
    path.write_text(json.dumps(doc) if isinstance(doc, dict) else doc)
    return path


@pytest.mark.parametrize("change, message", [
    (lambda p: p["radii"][3].__setitem__(0, 5.0), "perturbation 3 (patch"),
    (lambda p: p["radii"][4].__setitem__(1, 0.0), "perturbation 4 (patch"),
    (lambda p: p["radii"][5].__setitem__(2, -1.0), "zero or negative radius"),
    (lambda p: p["patch"].__setitem__(2, 999), "perturbation 2 refers to patch 999"),
    (lambda p: p["barycentric"].__setitem__(1, [0.5, 0.6, -0.1]), "perturbation 1"),
])
def test_bad_perturbations_are_named(tmp_path, bumpy_grid, change, message):
    from frepd.io.frep_format import frep_document

    doc = frep_document(bumpy_grid)
    change(doc["perturbations"])
    with pytest.raises(FrepdInputError, match=message.replace("(", r"\(")) as e:
        load_frep(write_doc(tmp_path, doc))
    assert "\n" not in str(e.value)


def test_support_outside_prism_message(tmp_path, bumpy_grid):
    from frepd.io.frep_format import frep_document

    doc = frep_document(bumpy_grid)
    doc["perturbations"]["radii"][7] = [1.0, 1.0, 0.01]
    message = r"perturbation 7 \(patch 2\) has a support that leaves its patch's prism"
    with pytest.raises(FrepdInputError, match=message):
        load_frep(write_doc(tmp_path, doc))


def test_bad_files_and_fields(tmp_path, bumpy_grid):
    from frepd.io.frep_format import frep_document

    doc = frep_document(bumpy_grid)
    nan_doc = json.dumps(doc).replace(str(doc["perturbations"]["height"][0]), "NaN", 1)
    cases = [
        (dict(doc, version=7), "unknown format version 7"),
        (nan_doc, "perturbations.height"),
        (dict(doc, base_mesh={"path": "nowhere.obj"}), "nowhere.obj"),
        ("{not json", "is not valid JSON at line 1, column 2"),
        (dict(doc, kind="gel"), "field 'kind'"),
    ]
    for i, (content, message) in enumerate(cases):
        with pytest.raises(FrepdInputError, match=message) as e:
            load_frep(write_doc(tmp_path, content, f"c{i}.frep"))
        assert "\n" not in str(e.value)
    (tmp_path / "garbage.obj").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)))
    with pytest.raises(FrepdInputError, match="garbage.obj"):
        load_frep(write_doc(tmp_path, dict(doc, base_mesh={"path": "garbage.obj"}), "g.frep"))
    (tmp_path / "words.obj").write_text("hello world\n")
    with pytest.raises(FrepdInputError, match="words.obj"):
        load_frep(write_doc(tmp_path, dict(doc, base_mesh={"path": "words.obj"}), "w.frep"))
    with pytest.raises(FrepdInputError, match="does not exist"):
        load_frep(tmp_path / "absent.frep")


def test_export_obj_ply_glb_usd(tmp_path, bumpy_grid):
    save_frep(bumpy_grid, tmp_path / "g.frep")
    frames = np.stack([bumpy_grid.vertices + [0, 0.1 * k, 0] for k in range(3)])
    np.savez(tmp_path / "states.npz", frames=frames)
    for suffix in ("obj", "ply", "glb", "usda"):
        out = tmp_path / f"g.{suffix}"
        result = runner.invoke(app, ["export", str(tmp_path / "g.frep"), "--state", str(tmp_path / "states.npz"),
                                     "--level", "3", "-o", str(out)])
        assert result.exit_code == 0, result.output
        assert out.stat().st_size > 1000
    mesh = trimesh.load(tmp_path / "g.obj", force="mesh", process=False)
    assert len(mesh.faces) == bumpy_grid.patch_count * 9
    assert mesh.vertices[:, 1].mean() == pytest.approx(0.2, abs=0.01)  # the last frame
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(tmp_path / "g.usda"))
    points = UsdGeom.Mesh.Get(stage, "/frepd/surface").GetPointsAttr()
    assert points.GetNumTimeSamples() == 3
    assert np.asarray(points.Get(2))[:, 1].mean() == pytest.approx(0.2, abs=0.01)


def lattice_heights(obj, level=24):
    """Float64 surface heights on a level-``level`` barycentric lattice of every patch (P×S)."""
    lattice = np.array([(level - i - j, i, j) for j in range(level + 1) for i in range(level + 1 - j)]) / level
    points = np.einsum("sk,pkd->psd", lattice, obj.vertices[obj.triangles]).reshape(-1, 3)
    heights = PatchField(obj, "cpu", "float64").surface_heights(points, np.repeat(np.arange(obj.patch_count),
                                                                                   len(lattice)))
    return heights.reshape(obj.patch_count, -1)


def test_surface_reach_bounds_the_sampled_surface_on_both_sides(bumpy_grid):
    heights, reach = lattice_heights(bumpy_grid), bumpy_grid.surface_reach()
    assert (reach >= 0).all()
    assert (reach[:, 1] >= heights.max(axis=1) - 1e-12).all()  # bumps
    assert (reach[:, 0] >= -heights.min(axis=1) - 1e-12).all()  # dents
    assert (heights.max(axis=1) > 1e-3).sum() > 10 and (heights.min(axis=1) < -1e-3).sum() > 3
    # a shell keeps either side's reach at its vertices; a solid only its bumps'
    clearance = bumpy_grid.vertex_clearance()
    for v in (0, 9, 17):
        around = np.flatnonzero((bumpy_grid.triangles == v).any(axis=1))
        assert clearance[v] == reach[around].max()
    solid = solid_object(*box_tets(3))
    solid.perturbations = random_perturbations(solid, per_patch=2, amplitude=0.5, seed=4)
    heights, reach = lattice_heights(solid), solid.surface_reach()
    assert (reach[:, 1] >= heights.max(axis=1) - 1e-12).all() and (reach[:, 0] >= -heights.min(axis=1) - 1e-12).all()
    clearance, outward = solid.vertex_clearance(), np.zeros(len(solid.vertices))
    np.maximum.at(outward, solid.triangles, reach[:, 1, None])
    assert np.array_equal(clearance, outward)


def test_surface_reach_is_the_peak_of_a_single_bump():
    obj = grid_shell((3, 2), cell_size=0.1)
    P = obj.patch_count
    rng = np.random.default_rng(8)
    r3 = rng.uniform(0.005, 0.01, P)
    centre = rng.uniform(-0.3, 0.3, P) * r3
    amplitude = rng.uniform(0.002, 0.008, P) * np.where(np.arange(P) % 2, 1.0, -1.0)
    obj.perturbations = {"patch": np.arange(P), "barycentric": np.full((P, 3), 1 / 3), "height": centre,
                         "radii": np.column_stack([np.full((P, 2), 0.01), r3]), "angle": np.zeros(P),
                         "amplitude": amplitude}
    obj.validate()
    # closed form on the centre column: the largest root of s·h = |f| (1 - ((s·h - c)/r3)²)³, by bisection
    # from above the support (float64), s the bump's side
    side = np.sign(amplitude)
    lo, hi = np.zeros(P), np.abs(amplitude).copy()
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        below = mid <= np.abs(amplitude) * np.clip(1 - ((side * mid - centre) / r3) ** 2, 0, None) ** 3
        # the excess h - G(h) is increasing above its last root here (one bump, |f| < r3)
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    peak = hi
    reach = obj.surface_reach()[np.arange(P), (side > 0).astype(int)]
    assert (reach >= peak - 1e-15).all()
    assert (reach - peak <= 3 * np.abs(amplitude) / 512).all()
    # the field's own height over the centre agrees
    centroids = obj.vertices[obj.triangles].mean(axis=1)
    heights = PatchField(obj, "cpu", "float64").surface_heights(centroids, np.arange(P))
    assert np.allclose(np.abs(heights), peak, atol=1e-12)


def test_surface_reach_stays_close_with_many_steep_bumps_per_patch():
    """64 overlapping bumps per patch: the bound still holds and stays within 1.3× of the
    highest sampled point (one Lipschitz constant per patch once gave 6–8×)."""
    obj = grid_shell((6, 4), cell_size=0.1)
    obj.perturbations = random_perturbations(obj, per_patch=64, amplitude=1.0, seed=3)
    heights, reach = lattice_heights(obj, level=32), obj.surface_reach()
    assert (reach[:, 1] >= heights.max(axis=1) - 1e-12).all() and (reach[:, 0] >= -heights.min(axis=1) - 1e-12).all()
    assert reach[:, 1].max() <= 1.3 * heights.max()
