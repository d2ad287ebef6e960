"""Rotations and projections of deformation gradients (Warp functions, no kernels).

The rotation of a 3x3 deformation gradient ``G`` comes from the principal invariants of its
stretch ``U = sqrt(GᵀG)`` (docs/design.md, "Local step"): closed-form (trigonometric) eigenvalues of ``C = GᵀG``,
``U⁻¹ = (i·C + iii·I)⁻¹ (C + ii·I)`` by Cayley-Hamilton and ``R = G U⁻¹``. Inverted,
degenerate or badly conditioned gradients fall back to an SVD whose smallest singular value
takes the sign of ``det G``, so ``R`` is always a proper rotation.
"""

import warp as wp

from frepd.precision import precision_of, scalar_types

T = scalar_types(__name__)
Real, Vec2, Vec3, Mat33 = T.Real, T.Vec2, T.Vec3, T.Mat33

# Below this eigenvalue ratio λmin/λmax of GᵀG the Cayley-Hamilton inverse loses digits
# (the rounding of the eigenvalues of C is relative to λmax) and the SVD takes over:
# singular-value ratio 1/10 in float32, 1/1000 in float64.
INVARIANTS_MIN_RATIO = 1.0e-2 if precision_of(__name__) == "float32" else 1.0e-6
VOLUME_PROJECTION_NEWTON_STEPS = 20
VOLUME_NEWTON_LOW, VOLUME_NEWTON_HIGH = 0.25, 4.0  # det G / target where Newton steps are used
VOLUME_TOLERANCE = 1.0e-6 if precision_of(__name__) == "float32" else 1.0e-11


@wp.func
def sym_eigenvalues(C: Mat33) -> Vec3:
    """Eigenvalues of a symmetric 3x3 matrix, descending (Smith's trigonometric formula)."""
    p1 = C[0, 1] * C[0, 1] + C[0, 2] * C[0, 2] + C[1, 2] * C[1, 2]
    q = (C[0, 0] + C[1, 1] + C[2, 2]) / Real(3.0)
    a = C[0, 0] - q
    b = C[1, 1] - q
    c = C[2, 2] - q
    p2 = a * a + b * b + c * c + Real(2.0) * p1
    if p2 <= Real(1.0e-24) * q * q:
        return Vec3(q, q, q)
    p = wp.sqrt(p2 / Real(6.0))
    B = (C - wp.identity(n=3, dtype=Real) * q) / p
    r = wp.clamp(wp.determinant(B) * Real(0.5), Real(-1.0), Real(1.0))
    phi = wp.acos(r) / Real(3.0)
    l1 = q + Real(2.0) * p * wp.cos(phi)
    l3 = q + Real(2.0) * p * wp.cos(phi + Real(2.0943951023931953))
    l2 = Real(3.0) * q - l1 - l3
    return Vec3(l1, l2, l3)


@wp.func
def svd_proper(G: Mat33):
    """SVD ``G = U diag(s) Vᵀ`` with det U = det V = +1; the smallest entry of s carries the
    sign of det G (negative for inverted elements). Computed in float64 for either precision:
    Warp's float32 svd3 deviates by up to 1e-3 on stretched elements."""
    Ud = wp.mat33d()
    sd = wp.vec3d()
    Vd = wp.mat33d()
    wp.svd3(wp.mat33d(G), Ud, sd, Vd)
    U = Mat33(Ud)
    s = Vec3(sd)
    V = Mat33(Vd)
    k = int(0)
    if s[1] < s[k]:
        k = 1
    if s[2] < s[k]:
        k = 2
    flip = Vec3(Real(1.0), Real(1.0), Real(1.0))
    flip[k] = Real(-1.0)
    if wp.determinant(U) < Real(0.0):
        U = U * wp.diag(flip)
        s[k] = -s[k]
    if wp.determinant(V) < Real(0.0):
        V = V * wp.diag(flip)
        s[k] = -s[k]
    return U, s, V


@wp.func
def rotation_from_invariants(G: Mat33, C: Mat33, lam: Vec3) -> Mat33:
    """R = G U⁻¹ with U⁻¹ = (i·C + iii·I)⁻¹ (C + ii·I); needs det G > 0 and lam = eig(C)."""
    s1 = wp.sqrt(wp.max(lam[0], Real(0.0)))
    s2 = wp.sqrt(wp.max(lam[1], Real(0.0)))
    s3 = wp.sqrt(wp.max(lam[2], Real(0.0)))
    i1 = s1 + s2 + s3
    i2 = s1 * s2 + s2 * s3 + s3 * s1
    i3 = s1 * s2 * s3
    eye = wp.identity(n=3, dtype=Real)
    u_inv = wp.inverse(C * i1 + eye * i3) * (C + eye * i2)
    return G * u_inv


@wp.func
def polar_rotation(G: Mat33) -> Mat33:
    """Rotation R of the polar decomposition G = R U, always proper (det R = +1)."""
    C = wp.transpose(G) * G
    lam = sym_eigenvalues(C)
    if wp.determinant(G) > Real(0.0) and lam[2] > Real(INVARIANTS_MIN_RATIO) * lam[0]:
        return rotation_from_invariants(G, C, lam)
    U, s, V = svd_proper(G)
    return U * wp.transpose(V)


@wp.func
def project_strain(G: Mat33, lo: Real, hi: Real) -> Mat33:
    """Closest matrix to G whose singular values lie in [lo, hi] (lo = hi = 1: the rotation)."""
    if lo >= Real(1.0) and hi <= Real(1.0):
        return polar_rotation(G)
    U, s, V = svd_proper(G)
    c = Vec3(wp.clamp(s[0], lo, hi), wp.clamp(s[1], lo, hi), wp.clamp(s[2], lo, hi))
    return U * wp.diag(c) * wp.transpose(V)


@wp.func
def symmetric_matrix(d: Vec3, o: Vec3) -> Mat33:
    """The symmetric 3x3 matrix with diagonal d = (s00, s11, s22) and off-diagonal o = (s01, s02, s12)."""
    return Mat33(d[0], o[0], o[1], o[0], d[1], o[2], o[1], o[2], d[2])


@wp.func
def symmetric_squared_norm(d: Vec3, o: Vec3) -> Real:
    """‖S‖² (Frobenius) of the symmetric matrix (d, o) (see :func:`symmetric_matrix`)."""
    return wp.dot(d, d) + Real(2.0) * wp.dot(o, o)


@wp.func
def symmetric_adjugate(d: Vec3, o: Vec3):
    """adj S of the symmetric matrix S = (d, o), symmetric too and in the same layout, and det S."""
    a = Vec3(d[1] * d[2] - o[2] * o[2], d[0] * d[2] - o[1] * o[1], d[0] * d[1] - o[0] * o[0])
    b = Vec3(o[1] * o[2] - o[0] * d[2], o[0] * o[2] - o[1] * d[1], o[0] * o[1] - d[0] * o[2])
    return a, b, d[0] * a[0] + o[0] * b[0] + o[1] * b[1]


@wp.func
def volume_newton(G: Mat33, R: Mat33, target: Real) -> Mat33:
    """R·U′ for a well-conditioned G = R U: Newton steps on the product of the singular values σ
    of U until it is ``target``, each moving every σ_k by c/σ_k, i.e. U ← U + c U⁻¹ (see
    :func:`project_volume`). The product is det U and the squared norm of its gradient
    (σ2σ3, σ1σ3, σ1σ2) is ‖adj U‖², so with U⁻¹ = adj U / det U the step is
    U ← U - (det U - target) adj U / ‖adj U‖²: no eigenvalues, no division but one per step,
    and U stays symmetric (six entries)."""
    S = wp.transpose(R) * G
    d = Vec3(S[0, 0], S[1, 1], S[2, 2])
    o = Vec3(S[0, 1] + S[1, 0], S[0, 2] + S[2, 0], S[1, 2] + S[2, 1]) * Real(0.5)
    for _ in range(VOLUME_PROJECTION_NEWTON_STEPS):
        ad, ao, det = symmetric_adjugate(d, o)
        excess = det - target
        if wp.abs(excess) <= Real(VOLUME_TOLERANCE) * target:
            break
        k = -excess / symmetric_squared_norm(ad, ao)
        d = d + ad * k
        o = o + ao * k
    return R * symmetric_matrix(d, o)


@wp.func
def project_volume(G: Mat33, vmin: Real, vmax: Real) -> Mat33:
    """Closest matrix (in singular values) to G whose determinant lies in [vmin, vmax].

    Newton steps on the singular values move each σ_k by c/σ_k with one scalar c, a function of
    σ; so with G = R U the same steps act on U as U ← U + c U⁻¹, and no SVD is needed unless the
    element is badly conditioned. Outside det G / target ∈ [1/4, 4] (inverted or collapsed
    elements among them) the target is R·target^(1/3)."""
    C = wp.transpose(G) * G
    lam = sym_eigenvalues(C)
    volume = wp.determinant(G)
    target = wp.clamp(volume, vmin, vmax)
    if volume == target:
        return G
    if volume < Real(VOLUME_NEWTON_LOW) * target or volume > Real(VOLUME_NEWTON_HIGH) * target:
        # Far from the set (collapsed, inverted or blown up) Newton on the product of singular
        # values can overshoot without bound; the rotation scaled to the target volume is a
        # point of the set and recovers the element.
        return polar_rotation(G) * wp.pow(target, Real(1.0 / 3.0))
    if lam[2] > Real(INVARIANTS_MIN_RATIO) * lam[0]:
        return volume_newton(G, rotation_from_invariants(G, C, lam), target)
    U, s, V = svd_proper(G)
    for _ in range(VOLUME_PROJECTION_NEWTON_STEPS):
        grad = Vec3(s[1] * s[2], s[0] * s[2], s[0] * s[1])
        g2 = wp.dot(grad, grad)
        if g2 > Real(0.0):
            s = s - grad * ((s[0] * s[1] * s[2] - target) / g2)
    return U * wp.diag(s) * wp.transpose(V)


@wp.func
def any_perpendicular(v: Vec3) -> Vec3:
    """A unit vector perpendicular to the unit vector v."""
    axis = Vec3(Real(1.0), Real(0.0), Real(0.0))
    if wp.abs(v[0]) > Real(0.5):
        axis = Vec3(Real(0.0), Real(1.0), Real(0.0))
    return wp.normalize(wp.cross(v, axis))


@wp.func
def degenerate_frame(g0: Vec3, g1: Vec3):
    """Orthonormal columns closest in spirit to a collapsed 3x2 gradient (g0, g1)."""
    a = g0
    b = g1
    if wp.dot(g1, g1) > wp.dot(g0, g0):
        a = g1
        b = g0
    if wp.length(a) <= Real(0.0):
        return Vec3(Real(1.0), Real(0.0), Real(0.0)), Vec3(Real(0.0), Real(1.0), Real(0.0))
    r0 = wp.normalize(a)
    rest = b - r0 * wp.dot(b, r0)
    r1 = any_perpendicular(r0)
    if wp.length(rest) > Real(1.0e-6) * wp.length(a):
        r1 = wp.normalize(rest)
    if wp.dot(g1, g1) > wp.dot(g0, g0):
        return r1, r0
    return r0, r1


@wp.func
def project_membrane(g0: Vec3, g1: Vec3, lo: Real, hi: Real):
    """Closest 3x2 matrix to (g0 | g1) whose singular values lie in [lo, hi]; returns its columns.

    Polar decomposition through the closed-form square root of the 2x2 C = GᵀG:
    sqrt(C) = (C + d I) / sqrt(tr C + 2 d), d = sqrt(det C) = |g0 x g1|."""
    c00 = wp.dot(g0, g0)
    c01 = wp.dot(g0, g1)
    c11 = wp.dot(g1, g1)
    trace = c00 + c11
    d = wp.length(wp.cross(g0, g1))
    if d <= Real(1.0e-6) * trace:
        return degenerate_frame(g0, g1)
    scale = Real(1.0) / (wp.sqrt(trace + Real(2.0) * d) * d)
    # R = G S⁻¹ with S⁻¹ = [[c11 + d, -c01], [-c01, c00 + d]] / (sqrt(tr + 2d) d)
    r0 = (g0 * (c11 + d) - g1 * c01) * scale
    r1 = (g1 * (c00 + d) - g0 * c01) * scale
    if lo >= Real(1.0) and hi <= Real(1.0):
        return r0, r1
    # Singular values and a function of S written as a*I + b*S, so the target is a*R + b*G.
    half_gap = wp.sqrt(wp.max((c00 - c11) * (c00 - c11) * Real(0.25) + c01 * c01, Real(0.0)))
    s1 = wp.sqrt(trace * Real(0.5) + half_gap)
    s2 = wp.sqrt(wp.max(trace * Real(0.5) - half_gap, Real(0.0)))
    t1 = wp.clamp(s1, lo, hi)
    t2 = wp.clamp(s2, lo, hi)
    a = t1
    b = Real(0.0)
    if s1 - s2 > Real(1.0e-7) * s1:
        b = (t1 - t2) / (s1 - s2)
        a = t1 - b * s1
    return r0 * a + g0 * b, r1 * a + g1 * b
