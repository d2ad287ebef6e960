"""Exact ray casting and surface heights: root isolation against numpy roots, thin features
against a dense float64 reference march, analytic depths, anti-aliasing and the filtered ground."""

import numpy as np
import pytest
import warp as wp
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq
from test_render import camera_rays

from frepd.errors import FrepdInputError
from frepd.geometry.field import PatchField
from frepd.geometry.patches import PatchObject
from frepd.precision import kernel_module
from frepd.render.camera import Camera
from frepd.render.renderer import PatchRenderer

patches64 = kernel_module("patches", "float64")


@wp.kernel
def first_crossings(coefficients: wp.array(dtype=patches64.Poly), out: wp.array(dtype=wp.float64)):
    i = wp.tid()
    c = coefficients[i]
    out[i] = patches64.first_crossing(c, c[0] >= wp.float64(0.0))


def first_crossing(c: np.ndarray) -> float:
    """The kernel's first crossing in [0, 1] of Σ c_k s^k (c lowest power first, ≤ 7 terms)."""
    padded = np.zeros((1, 7))
    padded[0, : len(c)] = c
    out = wp.zeros(1, dtype=wp.float64, device="cpu")
    wp.launch(first_crossings, 1, inputs=[wp.array(padded, dtype=patches64.Poly, device="cpu")], outputs=[out],
              device="cpu")
    return float(out.numpy()[0])


def root_tolerance(c: np.ndarray, root: float) -> float:
    """1e-9 plus the root's condition: the float64 evaluation error of Σ c_k s^k (Horner, about
    2·6·ε·Σ|c_k| on [0, 1]) over the slope there."""
    slope = abs(np.polynomial.Polynomial(c).deriv()(root)) if len(c) > 1 else 0.0
    return 1e-9 + 1e-14 * np.abs(c).sum() / max(slope, 1e-300)


coefficients = st.lists(st.one_of(st.just(0.0), st.floats(-1.0, 1.0).filter(lambda x: abs(x) > 1e-6)),
                        min_size=1, max_size=7)


@settings(max_examples=300, deadline=None)
@given(coefficients)
def test_first_crossing_matches_numpy_roots(c):
    """Random polynomials of degree ≤ 6: the first root in [0, 1] (numpy's companion-matrix
    roots), for well-conditioned cases (simple, separated roots; no near-tangency)."""
    c = np.array(c)
    assume(abs(c[0]) > 1e-6)
    p = np.polynomial.Polynomial(c).trim()
    roots = p.roots()
    near = roots[(np.abs(roots.imag) < 1e-2) & (roots.real > -0.01) & (roots.real < 1.01)]
    assume(np.all(np.abs(near.imag) < 1e-12))  # no complex pair close to [0, 1]: no near-touching
    real = np.sort(near.real)
    assume(np.all(np.diff(real) > 1e-3) and np.all(np.abs(p.deriv()(real)) > 1e-4))
    assume(np.all(np.abs(real) > 1e-6) and np.all(np.abs(real - 1) > 1e-6))
    inside = real[(real >= 0) & (real <= 1)]
    expected = inside[0] if len(inside) else -1.0
    assert first_crossing(c) == pytest.approx(expected, abs=1e-9)


@settings(max_examples=200, deadline=None)
@given(st.floats(0.001, 0.99), st.floats(1e-5, 0.05), st.lists(st.floats(-2.0, 3.0), max_size=2),
       st.floats(0.05, 1.0), st.floats(-1.0, 1.0), st.floats(0.5, 3.0))
def test_first_crossing_finds_a_thin_interval(start, gap, others, imag, real, scale):
    """A pair of roots gap ≤ 0.05 apart (a sliver of the other side, far thinner than a fixed
    march's step) is found at the first root in [0, 1], whatever else the polynomial does."""
    real_roots = np.array([start, start + gap, *others])
    assume(np.all(np.abs(real_roots) > 1e-6))  # the side at s = 0 is clear
    ordered = np.sort(real_roots)
    assume(np.all(np.diff(ordered) > 1e-6))
    c = scale * np.real(np.polynomial.polynomial.polyfromroots([*real_roots, complex(real, imag),
                                                                complex(real, -imag)]))
    expected = ordered[(ordered >= 0) & (ordered <= 1)][0]
    assert first_crossing(c) == pytest.approx(expected, abs=root_tolerance(c, expected))


# ---- scenes ------------------------------------------------------------------------------------

def one_patch(perturbations: list[tuple] | None = None) -> PatchObject:
    """A shell of one unit right triangle in the plane y = 0, normal +y (F' >= 0 below), with
    perturbations (barycentric, height, radii, amplitude), angle 0."""
    obj = PatchObject("shell", np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]),
                      np.array([[0, 1, 2]]), name="patch")
    rows = perturbations or []
    obj.perturbations = {
        "patch": np.zeros(len(rows), np.int64), "barycentric": np.array([r[0] for r in rows]).reshape(-1, 3),
        "height": np.array([r[1] for r in rows], float), "radii": np.array([r[2] for r in rows]).reshape(-1, 3),
        "angle": np.zeros(len(rows)), "amplitude": np.array([r[3] for r in rows], float)}
    obj.validate()
    return obj


def thin_features() -> PatchObject:
    """Narrow tall spikes, a dent, and a thin floating sheet (F' >= 0 only within about ±1.3 mm
    of height 35 mm): features far thinner than a 24th of a grazing ray's span or of the prism's
    height range (±0.16 m)."""
    return one_patch([((0.6, 0.2, 0.2), 0.0, (0.012, 0.012, 0.08), 0.05),
                      ((0.25, 0.5, 0.25), 0.0, (0.01, 0.02, 0.06), 0.04),
                      ((0.2, 0.25, 0.55), 0.0, (0.05, 0.05, 0.05), -0.02),
                      ((0.35, 0.3, 0.35), 0.035, (0.08, 0.06, 0.006), 0.04)])


def reference_value(obj: PatchObject, X: np.ndarray) -> np.ndarray:
    """F' of patch 0 at rest points X (..., 3), in float64 from the host description."""
    _, _, n = obj.frames()
    centers, _, _ = obj.world_perturbations()
    shapes = obj.shapes()
    value = -(X - obj.vertices[obj.triangles[0, 0]]) @ n[0]
    for c, A, f in zip(centers, shapes, obj.perturbations["amplitude"], strict=True):
        d = X - c
        value = value + f * np.maximum(1.0 - ((d @ A) * d).sum(axis=-1), 0.0) ** 3
    return value


def prism_span(obj: PatchObject, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit ray parameters (R,) of rays o + d t (d: R×3) through patch 0's prism: the
    height slab [lo, hi] along n and the three inner sides of the base triangle's edges."""
    n = obj.frames()[2][0]
    lo, hi = obj.prism_heights()[0]
    X = obj.vertices[obj.triangles[0]]
    inward = [np.cross(n, X[(e + 1) % 3] - X[e]) for e in range(3)]
    slabs = [(n, X[0], lo, hi)] + [(w / np.linalg.norm(w), X[e], 0.0, np.inf) for e, w in enumerate(inward)]
    t0, t1 = np.full(len(d), 1e-6), np.full(len(d), np.inf)
    for normal, point, a, b in slabs:
        start, rate = (o - point) @ normal, d @ normal
        with np.errstate(divide="ignore"):
            u, v = (a - start) / rate, (b - start) / rate
        t0, t1 = np.maximum(t0, np.minimum(u, v)), np.minimum(t1, np.maximum(u, v))
    return t0, t1


def reference_march(obj: PatchObject, o: np.ndarray, d: np.ndarray, steps: int = 4096):
    """First change of side of F' along each ray (d: R×3) inside the prism, by a float64 march of
    ``steps`` steps: (found R, t_before R, t_after R)."""
    t0, t1 = prism_span(obj, o, d)
    found = np.zeros(len(d), bool)
    before, after = np.full(len(d), np.inf), np.full(len(d), np.inf)
    crossing = np.flatnonzero(t0 < t1)
    for chunk in np.array_split(crossing, max(1, len(crossing) // 128)):
        t = t0[chunk, None] + (t1 - t0)[chunk, None] * np.linspace(0.0, 1.0, steps + 1)[None, :]
        side = reference_value(obj, o + d[chunk, None, :] * t[..., None]) >= 0
        changed = side != side[:, :1]
        k = np.argmax(changed, axis=1)
        hit = changed.any(axis=1)
        found[chunk] = hit
        before[chunk[hit]] = t[hit, k[hit] - 1]
        after[chunk[hit]] = t[hit, k[hit]]
    return found, before, after


GRAZING = Camera((-0.3, 0.05, -0.25), (0.45, 0.0, 0.45), fov=30.0)
OBLIQUE = Camera((-0.4, 0.5, -0.3), (0.35, 0.0, 0.35), fov=35.0)


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("camera", [GRAZING, OBLIQUE], ids=["grazing", "oblique"])
def test_thin_features_are_never_missed(precision, camera):
    """Every pixel where a 4096-step float64 march finds the surface is hit, no later than the
    march's bracket; and every extra hit is a real change of side of F'."""
    obj = thin_features()
    width, height = 64, 48
    _, depth = PatchRenderer([PatchField(obj, "cpu", precision)], shadows=False).render(width, height, camera,
                                                                                         supersample=1)
    depth = depth.reshape(-1)
    o, d = np.array(camera.eye), camera_rays(camera, width, height).reshape(-1, 3)
    found, before, after = reference_march(obj, o, d)
    assert found.sum() > 200
    hit = np.isfinite(depth)
    assert not np.any(found & ~hit), f"{np.sum(found & ~hit)} pixels missed"
    slack = 1e-4 if precision == "float32" else 3e-7  # the depth image is float32 (1.2e-7 relative)
    assert np.all(depth[found] <= after[found] + slack)
    assert np.mean(depth[found] >= before[found] - slack) > 0.99
    extra = hit & ~found
    assert extra.sum() <= 0.02 * found.sum()
    t = depth[extra, None] + np.array([-1.0, 1.0]) * (1e-3 if precision == "float32" else 1e-7)
    sides = reference_value(obj, o + d[extra, None, :] * t[..., None]) >= 0
    assert np.all(sides[:, 0] != sides[:, 1])


def analytic_first_root(obj: PatchObject, o: np.ndarray, d: np.ndarray) -> float:
    """First root of F' along o + d t in the prism, from numpy roots of the base plane's linear
    term and of the degree-6 polynomial inside the one perturbation's support (inf if none)."""
    t0, t1 = (float(v[0]) for v in prism_span(obj, o, d[None]))
    if not t0 < t1:
        return np.inf
    P = np.polynomial.Polynomial
    _, _, n = obj.frames()
    linear = P([-(o - obj.vertices[0]) @ n[0], -(d @ n[0])])
    candidates = [r.real for r in linear.roots()]
    if obj.perturbation_count:
        centers, _, _ = obj.world_perturbations()
        A, f, e = obj.shapes()[0], obj.perturbations["amplitude"][0], o - centers[0]
        Q = P([1.0 - e @ A @ e, -2.0 * (d @ A @ e), -(d @ A @ d)])
        inside_support = lambda t: Q(t) > 0  # noqa: E731
        candidates = [t for t in candidates if not inside_support(t)]
        candidates += [r.real for r in (linear + f * Q**3).roots() if abs(r.imag) < 1e-12 and inside_support(r.real)]
    roots = sorted(t for t in candidates if t0 <= t <= t1)
    return roots[0] if roots else np.inf


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("perturbed", [False, True], ids=["plane", "bump"])
def test_depth_matches_analytic_roots(precision, perturbed):
    """The flat base plane, and one patch with one perturbation: depth = the first root from
    numpy's polynomial roots, to 1e-5 of the scene size (1 m); no hit where there is none."""
    obj = one_patch([((0.4, 0.3, 0.3), 0.01, (0.15, 0.1, 0.12), 0.06)] if perturbed else None)
    camera = OBLIQUE
    width, height = 48, 36
    _, depth = PatchRenderer([PatchField(obj, "cpu", precision)], shadows=False).render(width, height, camera,
                                                                                         supersample=1)
    o, rays = np.array(camera.eye), camera_rays(camera, width, height).reshape(-1, 3)
    expected = np.array([analytic_first_root(obj, o, d) for d in rays])
    assert np.isfinite(expected).sum() > 300
    assert np.array_equal(np.isfinite(depth.reshape(-1)), np.isfinite(expected))
    finite = np.isfinite(expected)
    assert np.abs(depth.reshape(-1)[finite] - expected[finite]).max() < 1e-5


@pytest.mark.parametrize("precision, tol", [("float64", 1e-9), ("float32", 2e-6)])
def test_surface_height_matches_dense_reference(precision, tol):
    """Outermost root of F'(P + h n) over points of the patch (spikes, dent, thin floating
    sheet): dense 4096-step float64 march from the top, refined by Brent's method."""
    obj = thin_features()
    rng = np.random.default_rng(5)
    b = rng.dirichlet(np.ones(3), 300)
    b = np.vstack([b, [[0.35, 0.3, 0.35], [0.6, 0.2, 0.2], [0.25, 0.5, 0.25]]])
    P = b @ obj.vertices[obj.triangles[0]]
    heights = PatchField(obj, "cpu", precision).surface_heights(P, np.zeros(len(P), int))
    lo, hi = obj.prism_heights()[0]
    h = np.linspace(hi, lo, 4097)
    n = obj.frames()[2][0]
    for point, got in zip(P, heights, strict=True):
        values = reference_value(obj, point + h[:, None] * n)
        k = int(np.argmax(values >= 0))
        assert k > 0
        g = lambda s, x=point: reference_value(obj, x + s * n)  # noqa: E731
        expected = brentq(g, h[k], h[k - 1], xtol=1e-14)
        assert abs(got - expected) < tol
    assert heights.max() > 0.02  # the sheet and spike tops are found


# ---- anti-aliasing and the ground ----------------------------------------------------------------

def test_supersampling_is_the_box_filter_of_a_finer_image():
    """With s × s rays per pixel a pixel is the mean of the s × s pixels of an s-times finer
    one-ray image (same rays); edge pixels take intermediate values."""
    obj = thin_features()
    renderer = PatchRenderer([PatchField(obj, "cpu", "float64")], ground=-0.1)  # float64: the same rays
    s, width, height = 3, 40, 30
    coarse, _ = renderer.render(width, height, OBLIQUE, supersample=s)
    fine, fine_depth = renderer.render(s * width, s * height, OBLIQUE, supersample=1)
    box = fine.astype(float).reshape(height, s, width, s, 3).mean(axis=(1, 3))
    assert np.abs(coarse - box).max() <= 1.0  # each image rounds to uint8 once
    coverage = np.isfinite(fine_depth).reshape(height, s, width, s).mean(axis=(1, 3))
    partial = (coverage > 0) & (coverage < 1)
    assert partial.sum() > 20
    # an edge pixel's colour lies strictly inside the range of the samples it averages
    samples = fine.astype(float).reshape(height, s, width, s, 3)
    lum = lambda a: a.sum(axis=-1)  # noqa: E731
    lo, hi = lum(samples).min(axis=(1, 3)), lum(samples).max(axis=(1, 3))
    mixed = partial & (hi - lo > 30)
    assert mixed.sum() > 10
    assert np.all((lum(coarse.astype(float))[mixed] > lo[mixed]) & (lum(coarse.astype(float))[mixed] < hi[mixed]))


def test_distant_checkerboard_averages_to_the_mean_colour():
    """Looking at the horizon over the ground (no objects, one ray per pixel): near rows show the
    full checker contrast, far rows are filtered to the mean of the two colours."""
    camera = Camera((0.0, 0.3, 0.0), (0.0, 0.25, 10.0), fov=40.0)
    image, _ = PatchRenderer([], ground=0.0, shadows=False).render(160, 120, camera, supersample=1)
    ground = image.astype(float)
    rows = np.arange(120)
    # the horizon is the row whose ray is level; the ground starts just below it
    horizon = int(np.argmax(camera_rays(camera, 160, 120)[:, 0, 1] < 0))
    near = ground[rows > 100]
    far = ground[(rows > horizon) & (rows < horizon + 4)]
    assert np.ptp(near[..., 0]) > 25  # 0.78 vs 0.66 of full scale
    mean = 255 * (np.array([0.78, 0.78, 0.76]) + np.array([0.66, 0.67, 0.66])) / 2
    assert np.abs(far.reshape(-1, 3) - mean).max() < 6


def test_supersample_must_be_a_small_positive_integer():
    renderer = PatchRenderer([], ground=0.0)
    for bad in (0, 9, 2.0):
        with pytest.raises(FrepdInputError, match="supersample"):
            renderer.render(8, 8, supersample=bad)
# ---- rays through shared prism edges and vertices -------------------------------------------------

def folded_sheet(n: int = 4) -> PatchObject:
    """A 1 m square shell of n × n quads (two triangles each), its vertices raised by a smooth
    bump so that neighbouring patches meet at folds (their prisms' side planes differ)."""
    x, z = np.meshgrid(np.linspace(0.0, 1.0, n + 1), np.linspace(0.0, 1.0, n + 1), indexing="ij")
    y = 0.08 * np.sin(2.5 * x + 0.7) * np.cos(1.9 * z - 0.4)
    vertices = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    v = lambda i, j: i * (n + 1) + j  # noqa: E731
    triangles = [t for i in range(n) for j in range(n)
                 for t in ((v(i, j), v(i, j + 1), v(i + 1, j)), (v(i + 1, j), v(i, j + 1), v(i + 1, j + 1)))]
    obj = PatchObject("shell", vertices, np.array(triangles), name="sheet")
    obj.validate()
    return obj


def first_mesh_hit(vertices: np.ndarray, triangles: np.ndarray, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Closed-form float64 reference: the nearest intersection t of each ray o + d t (d: R×3)
    with the base mesh's triangles (the surface of a sheet without perturbations), inf if none."""
    A, B, C = (vertices[triangles[:, k]] for k in range(3))
    e1, e2 = B - A, C - A
    p = np.cross(d[:, None, :], e2[None])
    det = (p * e1[None]).sum(-1)
    s = o[:, None, :] - A[None]
    u = (p * s).sum(-1) / det
    q = np.cross(s, e1[None])
    v = (d[:, None, :] * q).sum(-1) / det
    t = (q * e2[None]).sum(-1) / det
    inside = (u >= -1e-12) & (v >= -1e-12) & (u + v <= 1 + 1e-12) & (t > 0)
    return np.where(inside, t, np.inf).min(axis=1)


def ray_kernel(k):
    """A kernel casting the rays (o[i], d[i]) against a PatchRenderer's scene in the precision
    of the render kernel module k: out[i] = the nearest hit's t, 1e30 if none."""
    Vec3, Real = k.T.Vec3, k.T.Real

    @wp.kernel(module="unique")
    def cast(scene: k.PatchScene, o: wp.array(dtype=Vec3), d: wp.array(dtype=Vec3), out: wp.array(dtype=Real)):
        i = wp.tid()
        t, p = k.trace_patches(scene, o[i], d[i], Real(1.0e30))
        out[i] = t

    return cast


def edge_and_vertex_rays(obj: PatchObject, delta: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """Rays from a 2 m high eye ring aimed at points of the interior edges (the edge's ends'
    mean and two other points along it) and at the interior vertices, each moved by delta (m)
    in a random direction across the surface: (origins R×3, unit directions R×3)."""
    edges = np.sort(np.concatenate([obj.triangles[:, [0, 1]], obj.triangles[:, [1, 2]], obj.triangles[:, [2, 0]]]),
                    axis=1)
    unique, count = np.unique(edges, axis=0, return_counts=True)
    interior = unique[count == 2]
    a, b = obj.vertices[interior[:, 0]], obj.vertices[interior[:, 1]]
    targets = [a + (b - a) * s for s in (0.5, 0.25, 0.8)]
    inner = np.flatnonzero(np.all((obj.vertices[:, [0, 2]] > 1e-9) & (obj.vertices[:, [0, 2]] < 1 - 1e-9), axis=1))
    targets = np.concatenate(targets + [obj.vertices[inner]])
    across = rng.normal(size=targets.shape)
    across[:, 1] = 0.0
    targets = targets + delta * across / np.linalg.norm(across, axis=1, keepdims=True)
    angle = rng.uniform(0.0, 2 * np.pi, len(targets))
    eyes = targets + np.stack([1.2 * np.cos(angle), np.full(len(targets), 2.0), 1.2 * np.sin(angle)], axis=1)
    d = targets - eyes
    return eyes, d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("delta", [0.0, 1e-12, 1e-10, 1e-8, 1e-6])
def test_rays_through_shared_edges_and_vertices_hit(precision, delta):
    """Rays aimed at the folds between patches and at the vertices where several meet, exactly
    or delta (m) away, all hit the sheet where the closed-form float64 ray-triangle
    intersection does: a root on the boundary between two prisms is reported by one of them."""
    obj = folded_sheet()
    renderer = PatchRenderer([PatchField(obj, "cpu", precision)], shadows=False)
    o, d = edge_and_vertex_rays(obj, delta, np.random.default_rng(11))
    expected = first_mesh_hit(obj.vertices, obj.triangles, o, d)
    assert np.isfinite(expected).all()
    t = renderer.k.T
    out = wp.zeros(len(o), dtype=t.Real, device="cpu")
    wp.launch(ray_kernel(renderer.k), len(o), device="cpu", outputs=[out],
              inputs=[renderer.scene, wp.array(o, dtype=t.Vec3, device="cpu"), wp.array(d, dtype=t.Vec3, device="cpu")])
    got = out.numpy().astype(float)
    missed = got >= 1e29
    assert not missed.any(), f"{missed.sum()} of {len(o)} rays missed"
    assert np.abs(got - expected).max() < (1e-5 if precision == "float32" else 1e-10)
