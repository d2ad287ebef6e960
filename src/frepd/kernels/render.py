"""Ray casting of deformed free-form patches (exact) and of triangle meshes, with Blinn-Phong
shading, shadow rays, a ground plane and a sky gradient.

Exact path: candidate patches come from a BVH over the world bounds of the deformed prisms;
each ray is mapped into the patch's rest space by Φ⁻¹ (an affine map keeps rays rays and the
ray parameter t), clipped by the prism's five planes (the side planes a little outward: a root
on the side shared by two prisms is in both), and the first change of sign of F' along
it (either way: a shell is seen from both sides) is found exactly by root isolation
(``patches.first_root``: breakpoints of the perturbations' supports, Bernstein subdivision of
the degree-6 polynomial between them). Normal ∝ -G⁻ᵀ∇F'."""

import warp as wp

from frepd.precision import kernel_module, precision_of, scalar_types

# Nothing here is differentiated: no adjoint code (it would double the compile time).
wp.set_module_options({"enable_backward": False})

T = scalar_types(__name__)
Real, Vec2, Vec3, Mat33 = T.Real, T.Vec2, T.Vec3, T.Mat33
patches = kernel_module("patches", precision_of(__name__))
shading = kernel_module("shading", precision_of(__name__))

NO_HIT = wp.constant(1.0e30)
# Each prism's side planes are moved out by this many units of roundoff of the ray's rest-space
# coordinates, so that neighbouring prisms overlap: a root on their shared side is in both.
EDGE_OVERLAP = wp.constant(Real(16.0 * (1.2e-7 if precision_of(__name__) == "float32" else 2.3e-16)))


@wp.func
def to_f32(v: Vec3) -> wp.vec3f:
    """v as a float32 vector (Warp's BVH and mesh queries take float32)."""
    return wp.vec3f(float(v[0]), float(v[1]), float(v[2]))


@wp.kernel
def prism_bounds(
    rest: wp.array(dtype=Vec3), triangles: wp.array(dtype=wp.vec3i), normals: wp.array(dtype=Vec3),
    heights: wp.array(dtype=Vec2), frame_origin: wp.array(dtype=Vec3), frame_gradient: wp.array(dtype=Mat33),
    lowers: wp.array(dtype=wp.vec3f), uppers: wp.array(dtype=wp.vec3f),
):
    """World-space bounds of each deformed prism: its six corners mapped by Φ."""
    p = wp.tid()
    tri = triangles[p]
    X1 = rest[tri[0]]
    lo = wp.vec3f(1.0e30, 1.0e30, 1.0e30)
    hi = wp.vec3f(-1.0e30, -1.0e30, -1.0e30)
    finite = bool(True)
    for k in range(3):
        for s in range(2):
            X = rest[tri[k]] + normals[p] * heights[p][s]
            x = to_f32(frame_origin[p] + frame_gradient[p] * (X - X1))
            if not wp.isfinite(x[0] + x[1] + x[2]):
                finite = False
            lo = wp.min(lo, x)
            hi = wp.max(hi, x)
    pad = wp.vec3f(1.0e-6, 1.0e-6, 1.0e-6) * (1.0 + wp.length(hi - lo))
    if not finite:
        # a collapsed (degenerate) deformed patch: park its box far away, rays never reach it
        lo = wp.vec3f(1.0e30, 1.0e30, 1.0e30)
        hi = lo
        pad = wp.vec3f(0.0, 0.0, 0.0)
    lowers[p] = lo - pad
    uppers[p] = hi + pad


@wp.func
def clip_slab(t0: Real, t1: Real, start: Real, rate: Real, lo: Real, hi: Real) -> Vec2:
    """Clip [t0, t1] to lo <= start + rate·t <= hi."""
    a = t0
    b = t1
    if wp.abs(rate) < Real(1.0e-20):
        if start < lo or start > hi:
            b = a - Real(1.0)
    else:
        u = (lo - start) / rate
        v = (hi - start) / rate
        a = wp.max(a, wp.min(u, v))
        b = wp.min(b, wp.max(u, v))
    return Vec2(a, b)


@wp.func
def hit_patch(
    p: int, o: Vec3, d: Vec3, t_max: Real,
    rest: wp.array(dtype=Vec3), triangles: wp.array(dtype=wp.vec3i), normals: wp.array(dtype=Vec3),
    heights: wp.array(dtype=Vec2), offsets: wp.array(dtype=wp.int32),
    centers: wp.array(dtype=Vec3), shapes: wp.array(dtype=Mat33), amplitudes: wp.array(dtype=Real),
    frame_origin: wp.array(dtype=Vec3), frame_inverse: wp.array(dtype=Mat33),
) -> Real:
    """Ray parameter of the first entry of the ray into patch p's solid part, or NO_HIT."""
    tri = triangles[p]
    X1 = rest[tri[0]]
    n = normals[p]
    Ginv = frame_inverse[p]
    O = X1 + Ginv * (o - frame_origin[p])
    D = Ginv * d
    span = Vec2(Real(1.0e-6), t_max)
    span = clip_slab(span[0], span[1], wp.dot(n, O - X1), wp.dot(n, D), heights[p][0], heights[p][1])
    overlap = EDGE_OVERLAP * (wp.length(O - X1) + wp.length(X1))
    for e in range(3):
        a = rest[tri[e]]
        b = rest[tri[(e + 1) % 3]]
        inward = wp.normalize(wp.cross(n, b - a))
        span = clip_slab(span[0], span[1], wp.dot(inward, O - a), wp.dot(inward, D), -overlap, Real(1.0e30))
    if span[0] >= span[1]:
        return Real(NO_HIT)
    u = patches.first_root(O + D * span[0], D, span[1] - span[0], X1, n, offsets[p], offsets[p + 1],
                           centers, shapes, amplitudes)
    if u < Real(0.0):
        return Real(NO_HIT)
    return span[0] + u


@wp.struct
class PatchScene:
    """The deformed patches as the ray caster reads them: BVH of the prism bounds, rest base mesh (m), prism
    normals and heights (m), CSR perturbations, frames Φ and one colour per patch."""

    bvh: wp.uint64
    rest: wp.array(dtype=Vec3)
    triangles: wp.array(dtype=wp.vec3i)
    normals: wp.array(dtype=Vec3)
    heights: wp.array(dtype=Vec2)
    offsets: wp.array(dtype=wp.int32)
    centers: wp.array(dtype=Vec3)
    shapes: wp.array(dtype=Mat33)
    amplitudes: wp.array(dtype=Real)
    frame_origin: wp.array(dtype=Vec3)
    frame_inverse: wp.array(dtype=Mat33)
    colors: wp.array(dtype=Vec3)
    count: int


@wp.struct
class View:
    """Camera and light: eye (m), its unit forward/right/up axes, tan of half the vertical field of view, unit
    direction to the light, ground height (m) and has_ground, checker cell (m), shadows (0/1), shadow-ray offset
    eps (m)."""

    eye: Vec3
    forward: Vec3
    right: Vec3
    up: Vec3
    tan_half: Real
    light: Vec3
    ground: Real
    has_ground: int
    checker: Real
    shadows: int
    eps: Real


@wp.func
def camera_direction(view: View, width: int, height: int, x: Real, y: Real) -> Vec3:
    """Unnormalized direction of the ray through image point (x, y) (pixels from the top left)."""
    aspect = Real(width) / Real(height)
    u = (Real(2.0) * x / Real(width) - Real(1.0)) * view.tan_half * aspect
    v = (Real(1.0) - Real(2.0) * y / Real(height)) * view.tan_half
    return view.forward + view.right * u + view.up * v


@wp.func
def sample_step_x(view: View, height: int, samples: int) -> Vec3:
    """Change of the unnormalized direction from one sample to the next along a row."""
    return view.right * (Real(2.0) * view.tan_half / (Real(height) * Real(samples)))


@wp.func
def sample_step_y(view: View, height: int, samples: int) -> Vec3:
    """Change of the unnormalized direction from one sample to the next down a column."""
    return view.up * (Real(-2.0) * view.tan_half / (Real(height) * Real(samples)))


@wp.func
def trace_patches(scene: PatchScene, o: Vec3, d: Vec3, t_max: Real):
    """Nearest exact hit: (t, patch) with t = NO_HIT when nothing is hit."""
    best = t_max
    best_patch = int(-1)
    if scene.count > 0:
        query = wp.bvh_query_ray(scene.bvh, to_f32(o), to_f32(d))
        p = int(0)
        while wp.bvh_query_next(query, p):
            t = hit_patch(p, o, d, best, scene.rest, scene.triangles, scene.normals, scene.heights, scene.offsets,
                          scene.centers, scene.shapes, scene.amplitudes, scene.frame_origin, scene.frame_inverse)
            if t < best:
                best = t
                best_patch = p
    if best_patch < 0:
        best = Real(NO_HIT)
    return best, best_patch


@wp.func
def patch_normal(scene: PatchScene, p: int, x: Vec3) -> Vec3:
    """Unit normal -G⁻ᵀ∇F' of patch p's deformed surface at world point x (m)."""
    tri = scene.triangles[p]
    X1 = scene.rest[tri[0]]
    Ginv = scene.frame_inverse[p]
    X = X1 + Ginv * (x - scene.frame_origin[p])
    g = patches.free_form_gradient(X, scene.normals[p], scene.offsets[p], scene.offsets[p + 1],
                                   scene.centers, scene.shapes, scene.amplitudes)
    return wp.normalize(-(wp.transpose(Ginv) * g))


@wp.func
def trace_mesh(mesh: wp.uint64, has_mesh: int, o: Vec3, d: Vec3, t_max: Real):
    """Nearest hit on a triangle mesh: (t or NO_HIT, face, u, v)."""
    if has_mesh != 0:
        q = wp.mesh_query_ray(mesh, to_f32(o), to_f32(d), float(t_max))
        if q.result:
            return Real(q.t), q.face, Real(q.u), Real(q.v)
    return Real(NO_HIT), int(-1), Real(0.0), Real(0.0)


@wp.func
def mesh_normal(mesh: wp.uint64, normals: wp.array(dtype=Vec3), face: int, u: Real, v: Real) -> Vec3:
    """Unit normal at hit (u, v) of triangle ``face``, interpolated from the vertex ``normals``."""
    i0 = wp.mesh_get_index(mesh, face * 3 + 0)
    i1 = wp.mesh_get_index(mesh, face * 3 + 1)
    i2 = wp.mesh_get_index(mesh, face * 3 + 2)
    return wp.normalize(normals[i0] * u + normals[i1] * v + normals[i2] * (Real(1.0) - u - v))


@wp.func
def ground_hit(view: View, o: Vec3, d: Vec3) -> Real:
    """Ray parameter t (m for a unit d) of o + t d on the ground plane, met from above, or NO_HIT."""
    if view.has_ground != 0 and d[1] < Real(0.0):
        t = (view.ground - o[1]) / d[1]
        if t > Real(0.0):
            return t
    return Real(NO_HIT)


@wp.func
def ground_footprint(view: View, r: Vec3, rx: Vec3, ry: Vec3) -> Vec2:
    """Extent (m, along world x and z) on the ground plane of the sample whose unnormalized ray
    direction is r and whose neighbours differ by rx, ry (ray differentials: the hit eye + r·t
    with t = (ground - eye_y) / r_y moves by t (δr - r δr_y / r_y))."""
    t = (view.ground - view.eye[1]) / r[1]
    dx = (rx - r * (rx[1] / r[1])) * t
    dy = (ry - r * (ry[1] / r[1])) * t
    return Vec2(wp.abs(dx[0]) + wp.abs(dy[0]), wp.abs(dx[2]) + wp.abs(dy[2]))


@wp.func
def patches_visible(scene: PatchScene, view: View, x: Vec3) -> Real:
    """1 if the light is visible from x (or shadows are off), else 0."""
    if view.shadows != 0:
        ts, ps = trace_patches(scene, x, view.light, Real(NO_HIT))
        if ps >= 0:
            return Real(0.0)
    return Real(1.0)


@wp.func
def mesh_visible(mesh: wp.uint64, has_mesh: int, view: View, x: Vec3) -> Real:
    """As :func:`patches_visible`, for a triangle mesh: 1 if the light is visible from x, else 0."""
    if view.shadows != 0:
        ts, fs, us, vs = trace_mesh(mesh, has_mesh, x, view.light, Real(NO_HIT))
        if fs >= 0:
            return Real(0.0)
    return Real(1.0)


@wp.func
def facing(n: Vec3, d: Vec3) -> Vec3:
    """n turned towards the viewer (shells are seen from both sides)."""
    if wp.dot(n, d) > Real(0.0):
        return -n
    return n


@wp.func
def ground_shade(view: View, x: Vec3, footprint: Vec2, lit: Real) -> Vec3:
    """Colour of ground point x: the filtered checker (footprint in m) darkened where ``lit`` is 0."""
    brightness = Real(0.55) + Real(0.45) * (Real(0.35) + Real(0.65) * lit)
    return shading.ground_color(x, footprint, view.checker) * brightness


@wp.func
def shade_patches(scene: PatchScene, view: View, r: Vec3, rx: Vec3, ry: Vec3):
    """Colour and hit distance (NO_HIT off the patches) of the ray along r (unnormalized); rx, ry
    are the direction steps to the neighbouring samples (for the ground filter)."""
    d = wp.normalize(r)
    t, p = trace_patches(scene, view.eye, d, Real(NO_HIT))
    tg = ground_hit(view, view.eye, d)
    color = shading.sky(d)
    hit = Real(NO_HIT)
    if p >= 0 and t < tg:
        x = view.eye + d * t
        n = facing(patch_normal(scene, p, x), d)
        color = shading.blinn_phong(scene.colors[p], n, d, view.light, patches_visible(scene, view, x + n * view.eps))
        hit = t
    elif tg < Real(NO_HIT):
        x = view.eye + d * tg
        lit = patches_visible(scene, view, x + Vec3(Real(0.0), view.eps, Real(0.0)))
        color = ground_shade(view, x, ground_footprint(view, r, rx, ry), lit)
    return color, hit


@wp.func
def shade_mesh(mesh: wp.uint64, has_mesh: int, normals: wp.array(dtype=Vec3), face_colors: wp.array(dtype=Vec3),
               view: View, r: Vec3, rx: Vec3, ry: Vec3):
    """As :func:`shade_patches`, for a triangle mesh."""
    d = wp.normalize(r)
    t, face, u, v = trace_mesh(mesh, has_mesh, view.eye, d, Real(NO_HIT))
    tg = ground_hit(view, view.eye, d)
    color = shading.sky(d)
    hit = Real(NO_HIT)
    if face >= 0 and t < tg:
        x = view.eye + d * t
        n = facing(mesh_normal(mesh, normals, face, u, v), d)
        lit = mesh_visible(mesh, has_mesh, view, x + n * view.eps)
        color = shading.blinn_phong(face_colors[face], n, d, view.light, lit)
        hit = t
    elif tg < Real(NO_HIT):
        x = view.eye + d * tg
        lit = mesh_visible(mesh, has_mesh, view, x + Vec3(Real(0.0), view.eps, Real(0.0)))
        color = ground_shade(view, x, ground_footprint(view, r, rx, ry), lit)
    return color, hit


@wp.func
def sample_direction(view: View, width: int, height: int, samples: int, px: int, py: int, i: int, j: int) -> Vec3:
    """Unnormalized direction of sample (i, j) of the samples × samples grid in pixel (px, py)."""
    k = Real(1.0) / Real(samples)
    return camera_direction(view, width, height, Real(px) + (Real(i) + Real(0.5)) * k,
                            Real(py) + (Real(j) + Real(0.5)) * k)


@wp.kernel
def render_patches(
    scene: PatchScene, view: View, samples: int, width: int, height: int,
    image: wp.array2d(dtype=wp.vec3f), depth: wp.array2d(dtype=wp.float32),
):
    """Pixel colour = mean of a samples × samples grid of rays (box-filtered anti-aliasing);
    depth = nearest patch hit among them (1e30 where none)."""
    py, px = wp.tid()
    rx = sample_step_x(view, height, samples)
    ry = sample_step_y(view, height, samples)
    color = Vec3()
    nearest = Real(NO_HIT)
    for j in range(samples):
        for i in range(samples):
            c, t = shade_patches(scene, view, sample_direction(view, width, height, samples, px, py, i, j), rx, ry)
            color = color + c
            nearest = wp.min(nearest, t)
    image[py, px] = to_f32(color / Real(float(samples * samples)))
    depth[py, px] = float(nearest)


@wp.kernel
def render_mesh(
    mesh: wp.uint64, has_mesh: int, normals: wp.array(dtype=Vec3), face_colors: wp.array(dtype=Vec3),
    view: View, samples: int, width: int, height: int,
    image: wp.array2d(dtype=wp.vec3f), depth: wp.array2d(dtype=wp.float32),
):
    """As :func:`render_patches`, for a triangle mesh."""
    py, px = wp.tid()
    rx = sample_step_x(view, height, samples)
    ry = sample_step_y(view, height, samples)
    color = Vec3()
    nearest = Real(NO_HIT)
    for j in range(samples):
        for i in range(samples):
            d = sample_direction(view, width, height, samples, px, py, i, j)
            c, t = shade_mesh(mesh, has_mesh, normals, face_colors, view, d, rx, ry)
            color = color + c
            nearest = wp.min(nearest, t)
    image[py, px] = to_f32(color / Real(float(samples * samples)))
    depth[py, px] = float(nearest)
