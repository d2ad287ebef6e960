"""Free-form patches (DESIGN §1-§2): evaluation of F' and ∇F', the surface height over a point
of a patch by 1-D root finding, the 4-point affine frames of deformed patches, and the
tessellation of the deformed surface.

A patch p has its base triangle (rest vertices X1, X2, X3), outward unit normal n and the
perturbations pert_offsets[p] .. pert_offsets[p+1]: centres c_i, shape matrices A_i, signed
amplitudes f_i. F'(X) = -n·(X - X1) + Σ f_i Q_i³, Q_i = 1 - (X - c_i)ᵀ A_i (X - c_i) where
positive; the object is F' >= 0.
"""

import warp as wp

from frepd.precision import precision_of, scalar_types

T = scalar_types(__name__)
Real, Vec2, Vec3, Mat33 = T.Real, T.Vec2, T.Vec3, T.Mat33

MARCH_STEPS = wp.constant(24)
BISECTION_STEPS = wp.constant(40 if precision_of(__name__) == "float64" else 28)


@wp.func
def free_form_value(
    X: Vec3, origin: Vec3, normal: Vec3, start: int, end: int,
    centers: wp.array(dtype=Vec3), shapes: wp.array(dtype=Mat33), amplitudes: wp.array(dtype=Real),
) -> Real:
    """F'(X) of one patch (m): signed distance to the base plane plus the perturbations."""
    value = -wp.dot(normal, X - origin)
    for i in range(start, end):
        d = X - centers[i]
        q = Real(1.0) - wp.dot(d, shapes[i] * d)
        if q > Real(0.0):
            value = value + amplitudes[i] * q * q * q
    return value


@wp.func
def free_form_gradient(
    X: Vec3, normal: Vec3, start: int, end: int,
    centers: wp.array(dtype=Vec3), shapes: wp.array(dtype=Mat33), amplitudes: wp.array(dtype=Real),
) -> Vec3:
    """∇F'(X) of one patch (dimensionless; points into the object)."""
    g = -normal
    for i in range(start, end):
        d = X - centers[i]
        Ad = shapes[i] * d
        q = Real(1.0) - wp.dot(d, Ad)
        if q > Real(0.0):
            g = g - Ad * (Real(6.0) * amplitudes[i] * q * q)
    return g


@wp.func
def surface_height(
    P: Vec3, origin: Vec3, normal: Vec3, heights: Vec2, start: int, end: int,
    centers: wp.array(dtype=Vec3), shapes: wp.array(dtype=Mat33), amplitudes: wp.array(dtype=Real),
) -> Real:
    """Outermost root h of F'(P + h n) = 0 in the prism's height range [lo, hi] (m): march down
    from hi (outside, F' < 0) to the first sign change, then bisect."""
    if start == end:
        return Real(0.0)
    lo = heights[0]
    hi = heights[1]
    step = (hi - lo) / Real(float(MARCH_STEPS))
    top = hi
    bottom = lo
    for k in range(MARCH_STEPS):
        h = hi - step * Real(k + 1)
        if free_form_value(P + normal * h, origin, normal, start, end, centers, shapes, amplitudes) >= Real(0.0):
            bottom = h
            top = h + step
            break
    for _ in range(BISECTION_STEPS):
        mid = Real(0.5) * (top + bottom)
        if free_form_value(P + normal * mid, origin, normal, start, end, centers, shapes, amplitudes) >= Real(0.0):
            bottom = mid
        else:
            top = mid
    return Real(0.5) * (top + bottom)


@wp.kernel
def evaluate(
    points: wp.array(dtype=Vec3), patch_of_point: wp.array(dtype=wp.int32),
    origins: wp.array(dtype=Vec3), normals: wp.array(dtype=Vec3), offsets: wp.array(dtype=wp.int32),
    centers: wp.array(dtype=Vec3), shapes: wp.array(dtype=Mat33), amplitudes: wp.array(dtype=Real),
    values: wp.array(dtype=Real), gradients: wp.array(dtype=Vec3),
):
    i = wp.tid()
    p = patch_of_point[i]
    X = points[i]
    values[i] = free_form_value(X, origins[p], normals[p], offsets[p], offsets[p + 1], centers, shapes, amplitudes)
    gradients[i] = free_form_gradient(X, normals[p], offsets[p], offsets[p + 1], centers, shapes, amplitudes)


@wp.kernel
def heights_at(
    points: wp.array(dtype=Vec3), patch_of_point: wp.array(dtype=wp.int32),
    origins: wp.array(dtype=Vec3), normals: wp.array(dtype=Vec3), heights: wp.array(dtype=Vec2),
    offsets: wp.array(dtype=wp.int32),
    centers: wp.array(dtype=Vec3), shapes: wp.array(dtype=Mat33), amplitudes: wp.array(dtype=Real),
    out: wp.array(dtype=Real),
):
    i = wp.tid()
    p = patch_of_point[i]
    out[i] = surface_height(points[i], origins[p], normals[p], heights[p], offsets[p], offsets[p + 1],
                            centers, shapes, amplitudes)


@wp.kernel
def patch_frames(
    q: wp.array(dtype=Vec3), triangles: wp.array(dtype=wp.vec3i), apex: wp.array(dtype=wp.int32),
    rest_inverse: wp.array(dtype=Mat33),
    frame_origin: wp.array(dtype=Vec3), frame_gradient: wp.array(dtype=Mat33), frame_inverse: wp.array(dtype=Mat33),
):
    """Φ(X) = x1 + G (X - X1), G = Ds Dm⁻¹ from the 3 base vertices and the apex: the
    boundary tetrahedron's fourth vertex (solids) or centroid + sqrt(2·area)·n (shells)."""
    p = wp.tid()
    tri = triangles[p]
    x1 = q[tri[0]]
    e1 = q[tri[1]] - x1
    e2 = q[tri[2]] - x1
    a = Vec3()
    if apex[p] >= 0:
        a = q[apex[p]] - x1
    else:
        c = wp.cross(e1, e2)
        area2 = wp.length(c)
        a = (e1 + e2) / Real(3.0) + c / area2 * wp.sqrt(area2)
    G = wp.matrix_from_cols(e1, e2, a) * rest_inverse[p]
    frame_origin[p] = x1
    frame_gradient[p] = G
    frame_inverse[p] = wp.inverse(G)


@wp.kernel
def tessellate(
    sample_patch: wp.array(dtype=wp.int32), sample_bary: wp.array(dtype=Vec3),
    sample_interior: wp.array(dtype=wp.int32),
    rest: wp.array(dtype=Vec3), triangles: wp.array(dtype=wp.vec3i),
    normals: wp.array(dtype=Vec3), heights: wp.array(dtype=Vec2), offsets: wp.array(dtype=wp.int32),
    centers: wp.array(dtype=Vec3), shapes: wp.array(dtype=Mat33), amplitudes: wp.array(dtype=Real),
    frame_origin: wp.array(dtype=Vec3), frame_gradient: wp.array(dtype=Mat33), frame_inverse: wp.array(dtype=Mat33),
    positions: wp.array(dtype=Vec3), out_normals: wp.array(dtype=Vec3),
):
    """Deformed surface samples: rest point P on the base triangle, its surface height h
    (0 on edges, where every perturbation vanishes), X = P + h n, x = Φ(X), and the outward
    normal ∝ -G⁻ᵀ ∇F'(X)."""
    s = wp.tid()
    p = sample_patch[s]
    tri = triangles[p]
    b = sample_bary[s]
    X1 = rest[tri[0]]
    P = X1 * b[0] + rest[tri[1]] * b[1] + rest[tri[2]] * b[2]
    n = normals[p]
    h = Real(0.0)
    if sample_interior[s] != 0:
        h = surface_height(P, X1, n, heights[p], offsets[p], offsets[p + 1], centers, shapes, amplitudes)
    X = P + n * h
    positions[s] = frame_origin[p] + frame_gradient[p] * (X - X1)
    g = free_form_gradient(X, n, offsets[p], offsets[p + 1], centers, shapes, amplitudes)
    out_normals[s] = wp.normalize(-(wp.transpose(frame_inverse[p]) * g))
