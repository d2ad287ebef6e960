"""Fuzzing (hypothesis): malformed .frep, mesh and scene inputs are refused with one
FrepdInputError sentence and valid ones load; property tests of the polar decomposition (through
the tetrahedral strain kernel), the surface height over a point and the patch frames, each
against an independent float64 reference."""

import json
import math

import meshio
import numpy as np
import pytest
import trimesh
import warp as wp
from conftest import box_tets, in_words, require_extra
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from reference import free_form, random_rotation

from frepd.errors import FrepdInputError
from frepd.geometry.field import PatchField
from frepd.geometry.generate import grid_shell, random_perturbations, solid_object
from frepd.geometry.patches import PatchObject
from frepd.io.checks import MAX_COORDINATE
from frepd.io.frep_format import frep_document, load_frep, save_frep
from frepd.io.meshes import load_solid, load_surface, load_tet_mesh
from frepd.precision import kernel_module, types_of
from frepd.scene import load_scene

FUZZ = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                       HealthCheck.too_slow])
json_scalars = (st.none() | st.booleans() | st.integers(-10**20, 10**20) | st.floats(allow_nan=True)
                | st.text(max_size=8))
json_values = st.recursive(json_scalars, lambda inner: st.lists(inner, max_size=4)
                           | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=20)


def refused_or_loaded(load, path):
    """``load(path)``: a FrepdInputError must be one sentence naming the file; anything else
    than FrepdInputError is a failure of the test."""
    try:
        return load(path)
    except FrepdInputError as exc:
        message = str(exc)
        assert "\n" not in in_words(message) and len(message) < 400 and path.name in message, message
        return None


# -- .frep files ----------------------------------------------------------------------------
def small_shell(seed: int = 0) -> PatchObject:
    obj = grid_shell((3, 2), cell_size=0.1)
    obj.perturbations = random_perturbations(obj, per_patch=2, amplitude=0.5, seed=seed)
    return obj


VALID_DOCUMENT = json.loads(json.dumps(frep_document(small_shell())))


def paths_of(doc, prefix=()):
    """Every (path, value) of a JSON document, containers included."""
    yield prefix, doc
    if isinstance(doc, dict):
        for key, value in doc.items():
            yield from paths_of(value, (*prefix, key))
    elif isinstance(doc, list):
        for index, value in enumerate(doc):
            yield from paths_of(value, (*prefix, index))


DOCUMENT_PATHS = [p for p, _ in paths_of(VALID_DOCUMENT) if p]


def replaced(doc, path, value):
    doc = json.loads(json.dumps(doc))
    target = doc
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return doc


@FUZZ
@given(document=json_values)
def test_arbitrary_json_is_refused_cleanly(tmp_path_factory, document):
    path = tmp_path_factory.mktemp("frep") / "fuzz.frep"
    path.write_text(json.dumps(document))
    assert refused_or_loaded(load_frep, path) is None


@FUZZ
@given(path=st.sampled_from(DOCUMENT_PATHS), value=json_values)
def test_mutated_frep_is_refused_cleanly_or_loads_valid(tmp_path_factory, path, value):
    file = tmp_path_factory.mktemp("frep") / "mutated.frep"
    file.write_text(json.dumps(replaced(VALID_DOCUMENT, path, value)))
    loaded = refused_or_loaded(load_frep, file)
    if loaded is not None:
        assert_satisfies_the_format(loaded[0])


def assert_satisfies_the_format(obj):
    """What loads obeys docs/frep-format.md, checked here from the arrays (not with frepd's
    validator): finite vertices, triangles indexing them with a nonzero area, perturbations on
    existing patches with finite fields, positive radii and barycentric coordinates >= 0 summing to 1."""
    V, F, pert = obj.vertices, obj.triangles, obj.perturbations
    assert obj.kind in ("solid", "shell")
    assert V.ndim == 2 and V.shape[1] == 3 and np.isfinite(V).all()
    assert F.ndim == 2 and F.shape[1] == 3 and F.min() >= 0 and F.max() < len(V)
    area = np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    assert np.all(area > 0)
    k = len(pert["patch"])
    assert np.all((pert["patch"] >= 0) & (pert["patch"] < len(F)))
    for key in ("barycentric", "height", "radii", "angle", "amplitude"):
        assert len(pert[key]) == k and np.isfinite(pert[key]).all(), key
    assert np.all(pert["radii"] > 0)
    bary = pert["barycentric"].reshape(k, 3)
    assert np.all(bary >= 0) and np.allclose(bary.sum(axis=1), 1.0, rtol=0, atol=1e-9)


@FUZZ
@given(data=st.binary(max_size=200))
def test_random_bytes_are_refused_cleanly(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("frep") / "bytes.frep"
    path.write_bytes(data)
    assert refused_or_loaded(load_frep, path) is None


@FUZZ
@given(seed=st.integers(0, 2**32 - 1), per_patch=st.integers(0, 4), amplitude=st.floats(0.0, 2.0))
def test_generated_objects_round_trip_exactly(tmp_path_factory, seed, per_patch, amplitude):
    obj = grid_shell((3, 2), cell_size=0.1)
    obj.perturbations = random_perturbations(obj, per_patch=per_patch, amplitude=amplitude, seed=seed)
    path = tmp_path_factory.mktemp("frep") / "made.frep"
    save_frep(obj, path)
    again, _, _ = load_frep(path)
    assert np.array_equal(again.vertices, obj.vertices) and np.array_equal(again.triangles, obj.triangles)
    for key, value in obj.perturbations.items():
        assert np.array_equal(again.perturbations[key], value), key


# -- meshes ---------------------------------------------------------------------------------
coordinates = st.floats(-2.0, 2.0) | st.sampled_from([math.nan, math.inf, -math.inf, 1e300, 0.0])


@st.composite
def obj_files(draw):
    """OBJ text: a few vertices (some NaN, inf or huge) and faces with indices in and out of range."""
    n = draw(st.integers(0, 6))
    vertices = draw(st.lists(st.tuples(coordinates, coordinates, coordinates), min_size=n, max_size=n))
    faces = draw(st.lists(st.tuples(*[st.integers(-n - 1, n + 1)] * 3), max_size=8))
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in vertices] + [f"f {a} {b} {c}" for a, b, c in faces]
    return "\n".join(lines) + "\n"


@FUZZ
@given(text=obj_files())
def test_fuzzed_obj_surfaces_are_refused_cleanly_or_valid(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("mesh") / "fuzz.obj"
    path.write_text(text)
    loaded = refused_or_loaded(load_surface, path)
    if loaded is not None:
        V, F = loaded
        assert np.isfinite(V).all() and np.abs(V).max() <= MAX_COORDINATE
        assert F.min() >= 0 and F.max() < len(V)
        twice_area = np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
        assert twice_area.min() > 0
        assert len(np.unique(np.sort(F, axis=1), axis=0)) == len(F)


@FUZZ
@given(data=st.binary(max_size=300), suffix=st.sampled_from([".obj", ".ply", ".stl", ".off"]))
def test_random_bytes_as_a_surface_are_refused_cleanly(tmp_path_factory, data, suffix):
    path = tmp_path_factory.mktemp("mesh") / f"bytes{suffix}"
    path.write_bytes(data)
    loaded = refused_or_loaded(load_surface, path)
    if loaded is not None:
        assert np.isfinite(loaded[0]).all()


@FUZZ
@given(points=st.lists(st.tuples(coordinates, coordinates, coordinates), min_size=1, max_size=8),
       tets=st.lists(st.tuples(*[st.integers(-1, 9)] * 4), min_size=1, max_size=6))
def test_fuzzed_tet_meshes_are_refused_cleanly_or_valid(tmp_path_factory, points, tets):
    path = tmp_path_factory.mktemp("mesh") / "fuzz.vtu"
    meshio.write(path, meshio.Mesh(np.asarray(points, dtype=np.float64), [("tetra", np.asarray(tets))]))
    loaded = refused_or_loaded(load_tet_mesh, path)
    if loaded is not None:
        V, T = loaded
        assert np.isfinite(V).all() and T.min() >= 0 and T.max() < len(V)
        det = np.linalg.det(np.stack([V[T[:, k]] - V[T[:, 0]] for k in (1, 2, 3)], axis=2))
        assert det.min() > 0  # every element positively oriented


@pytest.mark.slow
@settings(max_examples=4, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_convex_hulls_tetrahedralize_to_their_volume(tmp_path_factory, seed):
    """A valid closed surface loads as a solid (TetGen in its child process) filling its volume."""
    require_extra("tetgen")
    rng = np.random.default_rng(seed)
    hull = trimesh.convex.convex_hull(rng.normal(size=(12, 3)))
    path = tmp_path_factory.mktemp("mesh") / "hull.stl"
    hull.export(path)
    V, T = load_solid(path)
    volume = np.linalg.det(np.stack([V[T[:, k]] - V[T[:, 0]] for k in (1, 2, 3)], axis=2)).sum() / 6
    enclosed = trimesh.load(path).volume  # of the surface as stored (STL holds float32)
    assert abs(volume - enclosed) < 1e-9 * enclosed


# -- scene files ----------------------------------------------------------------------------
SCENE_KEYS = ["simulation.fps", "simulation.substeps", "simulation.frames", "simulation.damping",
              "simulation.device", "solver.method", "solver.iterations", "objects.0.kind", "objects.0.source",
              "objects.0.material.youngs_modulus", "objects.0.material.poisson_ratio", "objects.0.material.density",
              "objects.0.perturbations.per_patch", "objects.0.perturbations.amplitude", "objects.0.transform.size",
              "colliders.0.kind", "colliders.0.friction", "colliders.0.height", "output.frames", "render.width",
              "camera.direction", "no.such.key", "objects.7.name", "objects"]


@FUZZ
@given(key=st.sampled_from(SCENE_KEYS), value=json_values)
def test_scene_overrides_are_refused_cleanly_or_validated(key, value):
    try:
        scene = load_scene("spot-drop", {key: value})
    except FrepdInputError as exc:  # one line naming the scene (it may echo a long value)
        assert "\n" not in str(exc) and str(exc).startswith("spot-drop"), str(exc)
        return
    assert scene.simulation.fps > 0 and scene.simulation.substeps >= 1
    assert_override_took_effect(scene, key, value)


VALID_OVERRIDES = [("simulation.fps", 24), ("simulation.substeps", 3), ("simulation.frames", 5),
                   ("simulation.damping", 0.25), ("simulation.device", "cpu"), ("solver.method", "direct"),
                   ("solver.iterations", 17), ("objects.0.material.youngs_modulus", 2e5),
                   ("objects.0.material.poisson_ratio", 0.4), ("objects.0.material.density", 500),
                   ("objects.0.transform.size", 0.5), ("colliders.0.friction", 0.25), ("colliders.0.height", -0.1),
                   ("render.width", 320), ("camera.direction", [1.0, -0.5, 0.2])]


@pytest.mark.parametrize("key, value", VALID_OVERRIDES, ids=[k for k, _ in VALID_OVERRIDES])
def test_valid_scene_override_takes_effect(key, value):
    assert_override_took_effect(load_scene("spot-drop", {key: value}), key, value)


def assert_override_took_effect(scene, key, value):
    """An accepted override is the value the scene now holds at that key (numbers compared as
    numbers, since the schema may coerce 1 to 1.0 or "2" to 2)."""
    node = scene
    for part in key.split("."):
        node = node[int(part)] if part.isdigit() else getattr(node, part)
    if isinstance(value, bool) or value is None or isinstance(node, bool):
        assert node == value, (key, node, value)
    elif isinstance(node, int | float):
        assert math.isclose(float(node), float(value), rel_tol=1e-12), (key, node, value)
    elif isinstance(node, str):
        assert node == str(value), (key, node, value)
    elif isinstance(node, tuple | list) and isinstance(value, list):
        assert [float(x) for x in node] == pytest.approx([float(x) for x in value], rel=1e-12), (key, node, value)


# -- the polar decomposition, through the tetrahedral strain kernel -----------------------
def polar_reference_energy(G: np.ndarray) -> float:
    """½‖G - R‖² for the closest proper rotation R (float64 SVD): ½ Σ (σᵢ - 1)² with the smallest
    singular value negated when det G < 0."""
    s = np.linalg.svd(G, compute_uv=False)
    if np.linalg.det(G) < 0:
        s[-1] = -s[-1]
    return 0.5 * float(np.sum((s - 1.0) ** 2))


@st.composite
def deformation_gradients(draw):
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    s = np.asarray(draw(st.lists(st.floats(0.02, 5.0), min_size=3, max_size=3)))
    if draw(st.booleans()):
        s[2] = -s[2]  # an inverted element
    return random_rotation(rng) @ np.diag(s) @ random_rotation(rng).T


@settings(max_examples=60, deadline=None)
@given(G=deformation_gradients())
def test_strain_projection_is_the_closest_rotation(G):
    """The strain constraint (limits 1, 1) of one tetrahedron with Dm = I, weight 1: the kernel's
    energy ½‖G - P‖² equals the distance of G to the rotations from numpy's SVD (float64)."""
    k = kernel_module("constraints", "float64")
    t = types_of("float64")
    q = wp.array(np.vstack([np.zeros(3), G.T]), dtype=t.Vec3)  # x_j = G e_j
    energy = wp.zeros(1, dtype=t.Real)
    wp.launch(k.project_tets, 1, inputs=[q, wp.zeros_like(q), wp.array([[0, 1, 2, 3]], dtype=wp.vec4i),
                                         wp.array([np.eye(3)], dtype=t.Mat33), wp.array([1.0], dtype=t.Real),
                                         wp.array([[1.0, 1.0]], dtype=t.Vec2), k.STRAIN, 0, 0,
                                         wp.zeros(4, dtype=t.Vec3), energy])
    expected = polar_reference_energy(G)
    # the rotation from invariants loses digits with the conditioning of G until the SVD fallback
    # takes over (a wrong rotation would be off by O(1))
    assert abs(energy.numpy()[0] - expected) <= 1e-8 * max(1.0, expected)


# -- surface heights and patch frames -------------------------------------------------------
def one_patch_object(draw) -> PatchObject:
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    V = rng.normal(size=(3, 3))
    assume(np.linalg.norm(np.cross(V[1] - V[0], V[2] - V[0])) > 0.2)
    obj = PatchObject("shell", V, np.array([[0, 1, 2]]))
    assume(obj.inradius()[0] > 0.05)
    obj.perturbations = random_perturbations(obj, per_patch=draw(st.integers(1, 4)),
                                             amplitude=draw(st.floats(0.1, 3.0)), seed=int(rng.integers(2**31)))
    return obj


@pytest.mark.slow
@settings(max_examples=20, deadline=None)
@given(data=st.data())
def test_surface_height_is_the_outermost_root_of_a_dense_float64_search(data):
    """Over random points of a random bumpy patch: F'(P + h n) = 0 at the kernel's height, and a
    dense float64 scan of the prism finds no root above it."""
    obj = one_patch_object(data.draw)
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    b = rng.dirichlet((1.0, 1.0, 1.0), size=4)
    P = b @ obj.vertices
    patch = np.zeros(len(P), dtype=np.int64)
    h = PatchField(obj, "cpu", "float64").surface_heights(P, patch)
    _, _, n = obj.frames()
    lo, hi = obj.prism_heights()[0]
    scan = np.linspace(lo, hi, 1001)
    scale = max(1.0, float(np.abs(obj.perturbations["amplitude"]).max()))
    for k in range(len(P)):
        value, _ = free_form(obj, (P[k] + h[k] * n[0])[None], patch[:1])
        assert abs(value[0]) < 1e-9 * scale
        above = scan[scan > h[k] + 1e-9 * (hi - lo)]
        f, _ = free_form(obj, P[k] + above[:, None] * n[0], np.zeros(len(above), dtype=np.int64))
        assert np.all(f < 1e-12 * scale), "a root above the kernel's height"


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), kind=st.sampled_from(["solid", "shell"]))
def test_frames_follow_the_maps_that_keep_them_exact(seed, kind):
    """Positions q = A X + c give patch frames Φ(X) = A X + c exactly (origin A X1 + c, gradient
    A): any affine A for a solid (its apex is a vertex), a rotation times a scale for a shell
    (its apex is built along the deformed normal)."""
    rng = np.random.default_rng(seed)
    if kind == "solid":
        obj = solid_object(*box_tets(1), "box")
        A = random_rotation(rng) @ np.diag(rng.uniform(0.3, 2.0, 3)) @ random_rotation(rng).T
    else:
        obj = small_shell(seed % 1000)
        A = random_rotation(rng) * rng.uniform(0.3, 2.0)
    c = rng.normal(size=3)
    field = PatchField(obj, "cpu", "float64")
    field.update_frames(obj.vertices @ A.T + c)
    origin, gradient = field.frames()
    assert np.abs(gradient - A).max() < 1e-10
    assert np.abs(origin - (obj.vertices[obj.triangles[:, 0]] @ A.T + c)).max() < 1e-10
