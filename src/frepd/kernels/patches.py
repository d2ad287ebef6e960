"""Free-form patches (docs/design.md, "Free-form patches"): evaluation of F' and ∇F', the surface height over a point
of a patch by 1-D root finding, the 4-point affine frames of deformed patches, and the
tessellation of the deformed surface.

A patch p has its base triangle (rest vertices X1, X2, X3), outward unit normal n and the
perturbations pert_offsets[p] .. pert_offsets[p+1]: centres c_i, shape matrices A_i, signed
amplitudes f_i. F'(X) = -n·(X - X1) + Σ f_i Q_i³, Q_i = 1 - (X - c_i)ᵀ A_i (X - c_i) where
positive; the object is F' >= 0.
"""

import math

import warp as wp

from frepd.precision import precision_of, scalar_types

# Nothing here is differentiated: no adjoint code (it would double the compile time).
wp.set_module_options({"enable_backward": False})

T = scalar_types(__name__)
Real, Vec2, Vec3, Mat33 = T.Real, T.Vec2, T.Vec3, T.Mat33

# A degree-≤6 polynomial (coefficients, lowest power first), and the matrix taking its power
# coefficients on [0, 1] to its Bernstein coefficients: b_j = Σ_{k≤j} C(j,k)/C(6,k) a_k.
Poly = wp.types.vector(length=7, dtype=Real)
Mat77 = wp.types.matrix(shape=(7, 7), dtype=Real)
_BINOMIAL = [[math.comb(j, k) for k in range(7)] for j in range(7)]
TO_BERNSTEIN = wp.constant(Mat77(*[_BINOMIAL[j][k] / _BINOMIAL[6][k] for j in range(7) for k in range(7)]))
# Root isolation: dyadic subdivision down to 2^-MAX_LEVEL of a breakpoint interval, then
# safeguarded Newton on the isolated root down to ROOT_TOLERANCE of the interval.
MAX_LEVEL = wp.constant(16 if precision_of(__name__) == "float32" else 30)
MAX_VISITS = wp.constant(160)
REFINE_STEPS = wp.constant(32 if precision_of(__name__) == "float32" else 64)
ROOT_TOLERANCE = wp.constant(Real(4.0e-7 if precision_of(__name__) == "float32" else 1.0e-15))
# Breakpoints closer than this fraction of the segment to the current one count as passed.
BREAK_TOLERANCE = wp.constant(Real(1.0e-5 if precision_of(__name__) == "float32" else 1.0e-11))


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
def poly_value(c: Poly, s: Real) -> Real:
    """Σ c_k s^k (Horner)."""
    value = c[6]
    for k in range(5, -1, -1):
        value = value * s + c[k]
    return value


@wp.func
def bernstein_on(c: Poly, s0: Real, w: Real) -> Poly:
    """Bernstein coefficients on [s0, s0 + w] of the polynomial with power coefficients c: a
    Taylor shift to s0, a scaling by w, then the power-to-Bernstein matrix. The polynomial lies
    in the hull of these coefficients on that interval, and its first and last equal its values
    at the ends."""
    d = c
    if s0 != Real(0.0):
        for i in range(6):
            for j in range(5, i - 1, -1):
                d[j] = d[j] + s0 * d[j + 1]
    scale = Real(1.0)
    for k in range(7):
        d[k] = d[k] * scale
        scale = scale * w
    return TO_BERNSTEIN * d


@wp.func
def leaves(inside: bool, value: Real) -> bool:
    """True where a value is on the other side of 0 from ``inside`` (F' >= 0 is inside)."""
    return (value >= Real(0.0)) != inside


@wp.func
def refine_crossing(c: Poly, inside: bool, lo: Real, hi: Real) -> Real:
    """The point where the polynomial leaves the side ``inside`` between lo (on that side) and hi
    (across), to the working precision: Newton steps kept inside the shrinking bracket, a
    bisection wherever a step would leave it."""
    a = lo
    b = hi
    x = Real(0.5) * (lo + hi)
    for _ in range(REFINE_STEPS):
        value = c[6]
        slope = Real(0.0)
        for k in range(5, -1, -1):
            slope = slope * x + value
            value = value * x + c[k]
        if leaves(inside, value):
            b = x
        else:
            a = x
        step = x
        if slope != Real(0.0):
            step = x - value / slope
        if not (step > a and step < b):
            step = Real(0.5) * (a + b)
        if wp.abs(step - x) <= ROOT_TOLERANCE or b - a <= ROOT_TOLERANCE:
            return step
        x = step
    return x


@wp.func
def first_crossing(c: Poly, inside: bool) -> Real:
    """Smallest s in [0, 1] at which the polynomial Σ c_k s^k (degree ≤ 6) leaves the side
    ``inside``, or -1 if it stays there on all of [0, 1].

    Depth-first walk over the dyadic intervals [j 2^-l, (j+1) 2^-l], left to right, without a
    stack: an interval whose Bernstein coefficients all lie on the starting side holds no crossing
    and is skipped; one whose coefficients change side exactly once holds exactly one crossing,
    which is refined; any other is split in two. Intervals of 2^-MAX_LEVEL are settled by their
    end and middle values (a dip thinner than that may be skipped)."""
    level = int(0)
    index = int(0)
    for _ in range(MAX_VISITS):
        w = Real(1.0) / Real(float(1 << level))
        s0 = Real(float(index)) * w
        b = bernstein_on(c, s0, w)
        if leaves(inside, b[0]):
            return s0
        changes = int(0)
        across = bool(False)
        for k in range(1, 7):
            side = leaves(inside, b[k])
            if side != across:
                changes = changes + 1
                across = side
        if changes == 1:
            return refine_crossing(c, inside, s0, s0 + w)
        if changes > 1:
            if level < MAX_LEVEL:
                level = level + 1
                index = 2 * index
                continue
            if across:
                return refine_crossing(c, inside, s0, s0 + w)
            mid = s0 + Real(0.5) * w
            if leaves(inside, poly_value(c, mid)):
                return refine_crossing(c, inside, s0, mid)
        # no crossing in this interval: move on to the next one on its right
        while index % 2 == 1:
            index = index // 2
            level = level - 1
        if level == 0:
            return Real(-1.0)
        index = index + 1
    return Real(-1.0)


@wp.func
def first_root(
    O: Vec3, D: Vec3, length: Real, origin: Vec3, normal: Vec3, start: int, end: int,
    centers: wp.array(dtype=Vec3), shapes: wp.array(dtype=Mat33), amplitudes: wp.array(dtype=Real),
) -> Real:
    """Smallest u in [0, length] at which F'(O + D u) leaves the side of 0 it starts on (F' >= 0
    counts as inside), or -1 if it never does. D must be nonzero.

    Along the segment each Q_i is a quadratic in u, positive between its two roots; between
    consecutive roots (the breakpoints) F' is one polynomial of degree ≤ 6, searched exactly by
    :func:`first_crossing`. The breakpoints are swept left to right: each pass over the
    perturbations finds the next breakpoint and sums the polynomial of those active up to it."""
    lin0 = -wp.dot(normal, O - origin)
    lin1 = -wp.dot(normal, D)
    tolerance = BREAK_TOLERANCE * length
    a = Real(0.0)
    inside = bool(True)
    # at most 2 breakpoints per perturbation; the spare passes absorb breakpoints found again by rounding
    for step in range(4 * (end - start) + 2):
        P = O + D * a
        width = length - a
        c = Poly()
        c[0] = lin0 + lin1 * a
        c[1] = lin1
        if step == 0:
            inside = c[0] >= Real(0.0)
        for i in range(start, end):
            A = shapes[i]
            d = P - centers[i]
            q0 = Real(1.0) - wp.dot(d, A * d)
            q1 = Real(-2.0) * wp.dot(D, A * d)
            q2 = -wp.dot(D, A * D)
            disc = q1 * q1 - Real(4.0) * q2 * q0
            if q2 < Real(0.0) and disc > Real(0.0):
                # stable roots u_lo <= u_hi of q2 u² + q1 u + q0 (q2 < 0: Q > 0 between them)
                r = Real(-0.5) * (q1 + wp.sign(q1) * wp.sqrt(disc))
                if r == Real(0.0):
                    r = Real(-0.5) * wp.sqrt(disc)
                u_lo = wp.min(r / q2, q0 / r)
                u_hi = wp.max(r / q2, q0 / r)
                if u_lo > tolerance:
                    width = wp.min(width, u_lo)
                elif u_hi > tolerance:
                    width = wp.min(width, u_hi)
                    f = amplitudes[i]
                    c[0] = c[0] + f * q0 * q0 * q0
                    c[1] = c[1] + f * Real(3.0) * q0 * q0 * q1
                    c[2] = c[2] + f * Real(3.0) * q0 * (q0 * q2 + q1 * q1)
                    c[3] = c[3] + f * q1 * (q1 * q1 + Real(6.0) * q0 * q2)
                    c[4] = c[4] + f * Real(3.0) * q2 * (q1 * q1 + q0 * q2)
                    c[5] = c[5] + f * Real(3.0) * q1 * q2 * q2
                    c[6] = c[6] + f * q2 * q2 * q2
        # from u - a to s = (u - a) / width on [0, 1]
        scale = Real(1.0)
        for k in range(7):
            c[k] = c[k] * scale
            scale = scale * width
        s = first_crossing(c, inside)
        if s >= Real(0.0):
            return a + s * width
        a = a + width
        if a >= length - tolerance:
            return Real(-1.0)
    return Real(-1.0)


@wp.func
def surface_height(
    P: Vec3, origin: Vec3, normal: Vec3, heights: Vec2, start: int, end: int,
    centers: wp.array(dtype=Vec3), shapes: wp.array(dtype=Mat33), amplitudes: wp.array(dtype=Real),
) -> Real:
    """Outermost root h of F'(P + h n) = 0 in the prism's height range [lo, hi] (m): the first
    crossing met coming down from hi (outside, F' < 0), found exactly by :func:`first_root`."""
    if start == end:
        return Real(0.0)
    lo = heights[0]
    hi = heights[1]
    u = first_root(P + normal * hi, -normal, hi - lo, origin, normal, start, end, centers, shapes, amplitudes)
    if u < Real(0.0):
        # unreachable for valid heights (F' < 0 at hi, > 0 at lo): fall back to the base plane
        return Real(0.0)
    return hi - u


@wp.kernel
def evaluate(
    points: wp.array(dtype=Vec3), patch_of_point: wp.array(dtype=wp.int32),
    origins: wp.array(dtype=Vec3), normals: wp.array(dtype=Vec3), offsets: wp.array(dtype=wp.int32),
    centers: wp.array(dtype=Vec3), shapes: wp.array(dtype=Mat33), amplitudes: wp.array(dtype=Real),
    values: wp.array(dtype=Real), gradients: wp.array(dtype=Vec3),
):
    """F' (``values``) and ∇F' (``gradients``) at rest-space points (m), point i in patch patch_of_point[i]."""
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
    """Surface height h (m, along the patch normal) over each point of a base triangle, point i in patch
    patch_of_point[i] (:func:`surface_height`)."""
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
