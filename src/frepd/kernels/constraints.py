"""Local step of Projective Dynamics: every constraint projects its current configuration
onto its constraint set, independently, and writes the result to its own slots.

A constraint c reads ``A_c S_c q = Σ_j x_j c_jᵀ`` (a 3xk matrix, k <= 3) and projects it to
``p_c``. Its slots ``slot_offset + n·c + j`` (n vertices) receive its force on each of its
vertices j, ``w_c (p_c - A_c S_c q) c_j`` (minus the gradient of its energy; the right-hand-side
contribution ``w_c p_c c_j`` minus its row of ``K q``), and ``energy[offset + c]`` receives
``w_c/2 ‖A_c S_c q - p_c‖²``. Forces rather than right-hand sides: the global step's residual
``b - A q`` is then the inertia term plus the gathered slots, with no product with K, and the
difference ``p_c - A_c S_c q`` is formed where it is small (no cancellation of large terms in
float32). No atomics: the global step gathers the slots of each vertex, so results are
deterministic.

Every kernel reads a step's start ``q_start`` and the iterate ``q`` as the move from it (the
global step's unknown, docs/design.md, "Precision"), and computes in float64 whatever the
stored precision: the edges ``(x_j - x_i) + (q_j - q_i)`` of float32 values are exact in
float64, so the deformation gradient, its projection and the force carry the rounding of float64
(a strain's 1e-16, not float32's 6e-8 of G ≈ I; in float32 models the rotation stops within 1e-8
of the strain's size, below what a float32 force keeps), and only the forces and energies are
stored in the model's precision.
"""

import numpy as np
import warp as wp

from frepd.precision import kernel_module, precision_of, scalar_types, types_of

# Nothing here is differentiated: no adjoint code (it multiplies the CUDA compile time).
wp.set_module_options({"enable_backward": False})

T = scalar_types(__name__)  # what the arrays store
Real, Vec2, Vec3, Vec4, Mat22, Mat33 = T.Real, T.Vec2, T.Vec3, T.Vec4, T.Mat22, T.Mat33
A = types_of("float64")  # what the projections compute in
Wide, WVec3, WMat22, WMat33 = A.Real, A.Vec3, A.Mat22, A.Mat33
polar = kernel_module("polar", "float64")

STRAIN = wp.constant(0)
VOLUME = wp.constant(1)
INVARIANTS_MIN_RATIO = polar.INVARIANTS_MIN_RATIO
NEWTON_LOW, NEWTON_HIGH = polar.VOLUME_NEWTON_LOW, polar.VOLUME_NEWTON_HIGH
# tr U by Newton's method on its quartic: converged to rounding within 8 steps from its upper bound
TRACE_NEWTON_STEPS = 8
TRACE_TOLERANCE = 1.0e-15  # relative error of tr U
# plus this much per unit of ‖C - I‖² in float32 models: the force w (R - G) is of the strain's size, so
# R (as accurate as tr U) need only be accurate relative to it; this keeps its error below 2e-8 of the
# force for strains up to 1 (a float32 slot stores it to 6e-8) and saves a Newton step on large strains
TRACE_STRAIN_TOLERANCE = 1.0e-8 if precision_of(__name__) == "float32" else 0.0
# below this ‖C - I‖² the cubic bound of trace_upper_bound is the lower one, and sqrt(3 I) is not formed
SQUARE_ROOT_BOUND_STRAIN = 0.25


@wp.func
def position(q_start: wp.array(dtype=Vec3), q: wp.array(dtype=Vec3), i: int) -> WVec3:
    """Vertex i at the iterate (m, float64): its start plus its move, exact in float64."""
    return WVec3(q_start[i]) + WVec3(q[i])


@wp.func
def edge(q_start: wp.array(dtype=Vec3), q: wp.array(dtype=Vec3), i: int, j: int) -> WVec3:
    """x_j - x_i at the iterate (m, float64): the start's edge plus the moves' difference."""
    return (WVec3(q_start[j]) - WVec3(q_start[i])) + (WVec3(q[j]) - WVec3(q[i]))


@wp.func
def tet_gradient(q_start: wp.array(dtype=Vec3), q: wp.array(dtype=Vec3), tet: wp.vec4i, dm_inv: WMat33) -> WMat33:
    """Deformation gradient G = Ds Dm⁻¹ of one tetrahedron (float64)."""
    ds = wp.matrix_from_cols(edge(q_start, q, tet[0], tet[1]), edge(q_start, q, tet[0], tet[2]),
                             edge(q_start, q, tet[0], tet[3]))
    return ds * dm_inv


@wp.func
def write_tet_slots(B: WMat33, G: WMat33, P: WMat33, w: Wide, base: int, slots: wp.array(dtype=Vec3)):
    """Forces w (P - G) c_j of one tetrahedron (gradient G, projection P) to its 4 slots."""
    # c_{k+1} = row k of Dm⁻¹ and c_0 = -Σ rows: row k of w Dm⁻¹ (P - G)ᵀ is the force
    # w (P - G) c_{k+1} on vertex k+1, and vertex 0 gets minus their sum.
    F = B * wp.transpose(P - G) * w
    f1 = F[0]
    f2 = F[1]
    f3 = F[2]
    slots[base + 0] = Vec3(-(f1 + f2 + f3))
    slots[base + 1] = Vec3(f1)
    slots[base + 2] = Vec3(f2)
    slots[base + 3] = Vec3(f3)


@wp.func
def half_squared_distance(G: WMat33, P: WMat33, w: Wide) -> Real:
    """Energy w/2 ‖G - P‖² (J) of a constraint with weight w at G, projected to P."""
    d = G - P
    return Real(Wide(0.5) * w * wp.ddot(d, d))


@wp.func
def well_conditioned(volume: Wide, trace: Wide) -> wp.bool:
    """det G > 0 and λmin/λmax of GᵀG certainly above INVARIANTS_MIN_RATIO, from det G and
    tr GᵀG = ‖G‖² (the bound λmin/λmax ≥ 4 det(GᵀG) / tr(GᵀG)³)."""
    return volume > Wide(0.0) and Wide(4.0) * volume * volume > Wide(INVARIANTS_MIN_RATIO) * trace * trace * trace


@wp.func
def trace_upper_bound(cd: WVec3, co: WVec3):
    """An upper bound of tr U = Σ sqrt(1 + e_k) (e_k the eigenvalues of E = C - I, C = (cd, co)):
    Σ of 1 + e/2 - e²/8 + e³/16, which is >= sqrt(1 + e) for every e > -1 (the next Taylor term's
    remainder is negative) and off by O(e⁴), where sqrt(3 tr C) is off by O(e²): Newton's method,
    monotone from the right of the root, then needs one step near a rotation instead of two or three.
    Returns the bound and ‖E‖² = tr E²."""
    ed = cd - WVec3(Wide(1.0), Wide(1.0), Wide(1.0))
    a = ed[0] + ed[1] + ed[2]  # tr E
    norm = polar.symmetric_squared_norm(ed, co)  # tr E² = ‖E‖²
    ad, ao, det = polar.symmetric_adjugate(ed, co)
    cubic = a * a * a - Wide(1.5) * a * (a * a - norm) + Wide(3.0) * det  # tr E³ = a³ - 3 a II(E) + 3 det E
    return Wide(3.0) + Wide(0.5) * a - Wide(0.125) * norm + Wide(0.0625) * cubic, norm


@wp.func
def rotation_and_invariants(G: WMat33):
    """polar.polar_rotation(G) without the trigonometric eigenvalues of C = GᵀG, and the det G
    and tr C = ‖G‖² it computes on the way (the volume projection needs them too).

    The invariants of U = sqrt(C) follow from those of C: i3 = det G, i1 = tr U is the largest
    root of f(x) = x⁴ - 2 I x² - 8 i3 x + (I² - 4 II) (I, II the invariants of C), found by
    Newton's method from the lower of two upper bounds (trace_upper_bound, and sqrt(3 I) where
    ‖C - I‖² > SQUARE_ROOT_BOUND_STRAIN); right of the root f is convex (monotone, quadratic
    convergence; it stops once the next error, f''/(2 f') times the step squared, is below
    TRACE_TOLERANCE plus TRACE_STRAIN_TOLERANCE ‖C - I‖²), and i2 = (i1² - I)/2; then
    R = G U⁻¹ with U⁻¹ = (i1 C + i3)⁻¹ (C + i2) by Cayley–Hamilton, both factors symmetric and
    commuting (six entries each). The eigenvalue ratio test becomes the bound λmin/λmax ≥ 4 det C
    / I³; below it (and for inverted elements) the SVD path of polar.polar_rotation takes over."""
    g0 = WVec3(G[0, 0], G[1, 0], G[2, 0])
    g1 = WVec3(G[0, 1], G[1, 1], G[2, 1])
    g2 = WVec3(G[0, 2], G[1, 2], G[2, 2])
    cd = WVec3(wp.dot(g0, g0), wp.dot(g1, g1), wp.dot(g2, g2))  # C = (cd, co), symmetric
    co = WVec3(wp.dot(g0, g1), wp.dot(g0, g2), wp.dot(g1, g2))
    trace = cd[0] + cd[1] + cd[2]
    volume = wp.dot(g0, wp.cross(g1, g2))
    if not well_conditioned(volume, trace):
        return polar.polar_rotation(G), volume, trace
    constant = Wide(2.0) * polar.symmetric_squared_norm(cd, co) - trace * trace  # I² - 4 II, no cancellation
    bound, strain = trace_upper_bound(cd, co)
    x = bound
    if strain > Wide(SQUARE_ROOT_BOUND_STRAIN):
        x = wp.min(bound, wp.sqrt(Wide(3.0) * trace))
    tolerance = Wide(TRACE_TOLERANCE) + Wide(TRACE_STRAIN_TOLERANCE) * strain
    for _ in range(TRACE_NEWTON_STEPS):
        x2 = x * x
        f = (x2 - Wide(2.0) * trace) * x2 - Wide(8.0) * volume * x + constant
        df = Wide(4.0) * ((x2 - trace) * x - Wide(2.0) * volume)
        step = f / df
        x = x - step
        if step * step * (Wide(6.0) * x * x - Wide(2.0) * trace) <= tolerance * x * df:
            break
    i2 = Wide(0.5) * (x * x - trace)
    # adj M of M = i1 C + i3 I; U⁻¹ = adj M (C + i2 I) / det M, symmetric (the factors commute)
    ad, ao, det = polar.symmetric_adjugate(cd * x + WVec3(volume, volume, volume), co * x)
    nd = cd + WVec3(i2, i2, i2)
    scale = Wide(1.0) / det
    u00 = (ad[0] * nd[0] + ao[0] * co[0] + ao[1] * co[1]) * scale
    u11 = (ao[0] * co[0] + ad[1] * nd[1] + ao[2] * co[2]) * scale
    u22 = (ao[1] * co[1] + ao[2] * co[2] + ad[2] * nd[2]) * scale
    u01 = (ad[0] * co[0] + ao[0] * nd[1] + ao[1] * co[2]) * scale
    u02 = (ad[0] * co[1] + ao[0] * co[2] + ao[1] * nd[2]) * scale
    u12 = (ao[0] * co[1] + ad[1] * co[2] + ao[2] * nd[2]) * scale
    R = WMat33(
        G[0, 0] * u00 + G[0, 1] * u01 + G[0, 2] * u02,
        G[0, 0] * u01 + G[0, 1] * u11 + G[0, 2] * u12,
        G[0, 0] * u02 + G[0, 1] * u12 + G[0, 2] * u22,
        G[1, 0] * u00 + G[1, 1] * u01 + G[1, 2] * u02,
        G[1, 0] * u01 + G[1, 1] * u11 + G[1, 2] * u12,
        G[1, 0] * u02 + G[1, 1] * u12 + G[1, 2] * u22,
        G[2, 0] * u00 + G[2, 1] * u01 + G[2, 2] * u02,
        G[2, 0] * u01 + G[2, 1] * u11 + G[2, 2] * u12,
        G[2, 0] * u02 + G[2, 1] * u12 + G[2, 2] * u22,
    )
    return R, volume, trace


@wp.func
def rotation_without_eigenvalues(G: WMat33) -> WMat33:
    """The rotation of :func:`rotation_and_invariants`."""
    R, volume, trace = rotation_and_invariants(G)
    return R


@wp.kernel
def project_tets(
    q_start: wp.array(dtype=Vec3),
    q: wp.array(dtype=Vec3),
    tets: wp.array(dtype=wp.vec4i),
    dm_inv: wp.array(dtype=Mat33),
    weights: wp.array(dtype=Real),
    limits: wp.array(dtype=Vec2),
    mode: int,
    offset: int,
    slot_offset: int,
    slots: wp.array(dtype=Vec3),
    energy: wp.array(dtype=Real),
):
    """Local step of the tets (one thread each): G = Ds Dm⁻¹ at q_start + q (m), projected by ``mode``
    (STRAIN: the strain limits' clamped rotation, VOLUME: the volume-limited one), forces
    w (P - G) c_j (N) to the tet's four slots from ``slot_offset + 4c`` and energy w/2 ‖G - P‖² (J)
    to ``energy[offset + c]``."""
    c = wp.tid()
    B = WMat33(dm_inv[c])
    G = tet_gradient(q_start, q, tets[c], B)
    lo, hi = Wide(limits[c][0]), Wide(limits[c][1])
    P = G
    if mode == STRAIN:
        if lo >= Wide(1.0) and hi <= Wide(1.0):
            P = rotation_without_eigenvalues(G)
        else:
            P = polar.project_strain(G, lo, hi)
    else:
        P = polar.project_volume(G, lo, hi)
    w = Wide(weights[c])
    write_tet_slots(B, G, P, w, slot_offset + 4 * c, slots)
    energy[offset + c] = half_squared_distance(G, P, w)


@wp.func
def volume_projection_from(G: WMat33, volume: Wide, trace: Wide, R: WMat33, vmin: Wide, vmax: Wide) -> WMat33:
    """polar.project_volume(G, vmin, vmax), re-using det G, ‖G‖² and the rotation R of G.

    Where the volume projection uses the rotation (far from the set, or near it and well
    conditioned) det G > 0 or the far branch holds, so R is the rotation it would compute."""
    target = wp.clamp(volume, vmin, vmax)
    if volume == target:
        return G
    if volume < Wide(NEWTON_LOW) * target or volume > Wide(NEWTON_HIGH) * target:
        return R * wp.pow(target, Wide(1.0 / 3.0))
    if well_conditioned(volume, trace):
        return polar.volume_newton(G, R, target)
    return polar.project_volume(G, vmin, vmax)  # badly conditioned: the SVD path


@wp.kernel
def project_strain_volume(
    q_start: wp.array(dtype=Vec3),
    q: wp.array(dtype=Vec3),
    tets: wp.array(dtype=wp.vec4i),
    dm_inv: wp.array(dtype=Mat33),
    strain_weights: wp.array(dtype=Real),
    strain_limits: wp.array(dtype=Vec2),
    volume_index: wp.array(dtype=wp.int32),
    volume_weights: wp.array(dtype=Real),
    volume_limits: wp.array(dtype=Vec2),
    strain_offset: int,
    strain_slot_offset: int,
    volume_offset: int,
    volume_slot_offset: int,
    slots: wp.array(dtype=Vec3),
    energy: wp.array(dtype=Real),
):
    """Strain constraint c and, where volume_index[c] = v >= 0, volume constraint v of the
    same tetrahedron, from one G and one rotation: writes what ``project_tets`` with STRAIN
    (over the strain group) and with VOLUME (over the volume group) write, the strain part
    exactly and the volume part to rounding (its rotation comes from rotation_and_invariants
    and its Newton steps from the stretch matrix, rather than from the eigenvalues of GᵀG)."""
    c = wp.tid()
    B = WMat33(dm_inv[c])
    G = tet_gradient(q_start, q, tets[c], B)
    v = volume_index[c]
    R, volume, trace = rotation_and_invariants(G)
    lo, hi = Wide(strain_limits[c][0]), Wide(strain_limits[c][1])
    P = R
    if lo < Wide(1.0) or hi > Wide(1.0):
        P = polar.project_strain(G, lo, hi)
    w = Wide(strain_weights[c])
    write_tet_slots(B, G, P, w, strain_slot_offset + 4 * c, slots)
    energy[strain_offset + c] = half_squared_distance(G, P, w)
    if v >= 0:
        vlim = volume_limits[v]
        Pv = volume_projection_from(G, volume, trace, R, Wide(vlim[0]), Wide(vlim[1]))
        wv = Wide(volume_weights[v])
        write_tet_slots(B, G, Pv, wv, volume_slot_offset + 4 * v, slots)
        energy[volume_offset + v] = half_squared_distance(G, Pv, wv)


def volume_index_of(strain_tets: np.ndarray, volume_tets: np.ndarray) -> np.ndarray:
    """For each strain constraint (row of ``strain_tets``, M×4) the index of the volume
    constraint on the same tetrahedron in ``volume_tets`` (V×4), or -1: the ``volume_index``
    argument of :func:`project_strain_volume`. Raises ValueError if some volume constraint's
    tetrahedron has no strain constraint (the fused kernel could not reach it)."""
    strain_tets = np.asarray(strain_tets, dtype=np.int64)
    volume_tets = np.asarray(volume_tets, dtype=np.int64)
    index = np.full(len(strain_tets), -1, dtype=np.int32)
    if strain_tets.shape == volume_tets.shape and np.array_equal(strain_tets, volume_tets):
        index[:] = np.arange(len(strain_tets), dtype=np.int32)
        return index
    key = lambda t: np.ascontiguousarray(t).view(np.dtype((np.void, 32))).ravel()  # noqa: E731
    strain_keys, volume_keys = key(strain_tets), key(volume_tets)
    order = np.argsort(strain_keys)
    position = np.searchsorted(strain_keys[order], volume_keys).clip(0, max(len(order) - 1, 0))
    found = order[position] if len(order) else np.zeros(0, dtype=np.int64)
    if len(volume_tets) and not np.all(strain_keys[found] == volume_keys):
        raise ValueError("a volume constraint's tetrahedron has no strain constraint; launch project_tets twice")
    index[found] = np.arange(len(volume_tets), dtype=np.int32)
    return index


@wp.kernel
def project_triangles(
    q_start: wp.array(dtype=Vec3),
    q: wp.array(dtype=Vec3),
    tris: wp.array(dtype=wp.vec3i),
    dm_inv: wp.array(dtype=Mat22),
    weights: wp.array(dtype=Real),
    limits: wp.array(dtype=Vec2),
    offset: int,
    slot_offset: int,
    slots: wp.array(dtype=Vec3),
    energy: wp.array(dtype=Real),
):
    """Local step of the shell membranes (one thread per triangle): the 3×2 deformation gradient at
    q_start + q (m) projected to the strain limits, forces (N) to the triangle's three slots and
    the energy (J) to ``energy[offset + c]``."""
    c = wp.tid()
    tri = tris[c]
    e1 = edge(q_start, q, tri[0], tri[1])
    e2 = edge(q_start, q, tri[0], tri[2])
    B = WMat22(dm_inv[c])
    g0 = e1 * B[0, 0] + e2 * B[1, 0]
    g1 = e1 * B[0, 1] + e2 * B[1, 1]
    t0, t1 = polar.project_membrane(g0, g1, Wide(limits[c][0]), Wide(limits[c][1]))
    w = Wide(weights[c])
    d0 = g0 - t0
    d1 = g1 - t1
    f1 = (d0 * B[0, 0] + d1 * B[0, 1]) * (-w)
    f2 = (d0 * B[1, 0] + d1 * B[1, 1]) * (-w)
    base = slot_offset + 3 * c
    slots[base + 0] = Vec3(-(f1 + f2))
    slots[base + 1] = Vec3(f1)
    slots[base + 2] = Vec3(f2)
    energy[offset + c] = Real(Wide(0.5) * w * (wp.dot(d0, d0) + wp.dot(d1, d1)))


@wp.kernel
def project_hinges(
    q_start: wp.array(dtype=Vec3),
    q: wp.array(dtype=Vec3),
    hinges: wp.array(dtype=wp.vec4i),
    coefficients: wp.array(dtype=Vec4),
    rest_curvature: wp.array(dtype=Real),
    weights: wp.array(dtype=Real),
    offset: int,
    slot_offset: int,
    slots: wp.array(dtype=Vec3),
    energy: wp.array(dtype=Real),
):
    """Bending: the hinge's curvature vector keeps its current direction and its rest length. The
    coefficients sum to zero, so the curvature is formed from the edges to vertex 0 of the hinge."""
    c = wp.tid()
    h = hinges[c]
    k = coefficients[c]
    e = (edge(q_start, q, h[0], h[1]) * Wide(k[1]) + edge(q_start, q, h[0], h[2]) * Wide(k[2])
         + edge(q_start, q, h[0], h[3]) * Wide(k[3]))
    length = wp.length(e)
    target = e
    if length > Wide(0.0):
        target = e * (Wide(rest_curvature[c]) / length)
    w = Wide(weights[c])
    d = e - target
    base = slot_offset + 4 * c
    for j in range(4):
        slots[base + j] = Vec3(d * (-Wide(k[j]) * w))
    energy[offset + c] = Real(Wide(0.5) * w * wp.dot(d, d))


@wp.kernel
def project_attachments(
    q_start: wp.array(dtype=Vec3),
    q: wp.array(dtype=Vec3),
    vertices: wp.array(dtype=wp.int32),
    targets: wp.array(dtype=Vec3),
    weights: wp.array(dtype=Real),
    offset: int,
    slot_offset: int,
    slots: wp.array(dtype=Vec3),
    energy: wp.array(dtype=Real),
):
    """Local step of the soft attachments: vertex ``vertices[c]`` pulled to ``targets[c]`` (m) with
    weight ``weights[c]`` (N/m); force -w (x - target) (N) to its slot, energy w/2 ‖x - target‖² (J)
    (x = q_start + q)."""
    c = wp.tid()
    d = position(q_start, q, vertices[c]) - WVec3(targets[c])
    w = Wide(weights[c])
    slots[slot_offset + c] = Vec3(d * (-w))
    energy[offset + c] = Real(Wide(0.5) * w * wp.dot(d, d))
