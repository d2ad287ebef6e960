"""Local step of Projective Dynamics: every constraint projects its current configuration
onto its constraint set, independently, and writes the result to its own slots.

A constraint c reads ``A_c S_c q = Σ_j x_j c_jᵀ`` (a 3xk matrix, k <= 3) and projects it to
``p_c``. Its slots ``slot_offset + n·c + j`` (n vertices) receive its right-hand-side
contribution ``w_c p_c c_j`` to each of its vertices j, and ``energy[offset + c]`` receives
``w_c/2 ‖A_c S_c q - p_c‖²``. No atomics: the global step gathers the slots of each vertex,
so results are deterministic.
"""

import warp as wp

from frepd.precision import kernel_module, precision_of, scalar_types

T = scalar_types(__name__)
Real, Vec2, Vec3, Vec4, Mat22, Mat33 = T.Real, T.Vec2, T.Vec3, T.Vec4, T.Mat22, T.Mat33
polar = kernel_module("polar", precision_of(__name__))

STRAIN = wp.constant(0)
VOLUME = wp.constant(1)


@wp.func
def tet_gradient(q: wp.array(dtype=Vec3), tet: wp.vec4i, dm_inv: Mat33) -> Mat33:
    """Deformation gradient G = Ds Dm⁻¹ of one tetrahedron."""
    x0 = q[tet[0]]
    ds = wp.matrix_from_cols(q[tet[1]] - x0, q[tet[2]] - x0, q[tet[3]] - x0)
    return ds * dm_inv


@wp.kernel
def project_tets(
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
    c = wp.tid()
    B = dm_inv[c]
    G = tet_gradient(q, tets[c], B)
    lim = limits[c]
    P = G
    if mode == STRAIN:
        P = polar.project_strain(G, lim[0], lim[1])
    else:
        P = polar.project_volume(G, lim[0], lim[1])
    w = weights[c]
    # c_{k+1} = row k of Dm⁻¹ and c_0 = -Σ rows: row k of w Dm⁻¹ Pᵀ is the contribution
    # w P c_{k+1} to vertex k+1, and vertex 0 gets minus their sum.
    F = B * wp.transpose(P) * w
    f1 = F[0]
    f2 = F[1]
    f3 = F[2]
    base = slot_offset + 4 * c
    slots[base + 0] = -(f1 + f2 + f3)
    slots[base + 1] = f1
    slots[base + 2] = f2
    slots[base + 3] = f3
    d = G - P
    energy[offset + c] = Real(0.5) * w * wp.ddot(d, d)


@wp.kernel
def project_triangles(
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
    c = wp.tid()
    tri = tris[c]
    e1 = q[tri[1]] - q[tri[0]]
    e2 = q[tri[2]] - q[tri[0]]
    B = dm_inv[c]
    g0 = e1 * B[0, 0] + e2 * B[1, 0]
    g1 = e1 * B[0, 1] + e2 * B[1, 1]
    lim = limits[c]
    t0, t1 = polar.project_membrane(g0, g1, lim[0], lim[1])
    w = weights[c]
    f1 = (t0 * B[0, 0] + t1 * B[0, 1]) * w
    f2 = (t0 * B[1, 0] + t1 * B[1, 1]) * w
    base = slot_offset + 3 * c
    slots[base + 0] = -(f1 + f2)
    slots[base + 1] = f1
    slots[base + 2] = f2
    d0 = g0 - t0
    d1 = g1 - t1
    energy[offset + c] = Real(0.5) * w * (wp.dot(d0, d0) + wp.dot(d1, d1))


@wp.kernel
def project_hinges(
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
    """Bending: the hinge's curvature vector keeps its current direction and its rest length."""
    c = wp.tid()
    h = hinges[c]
    k = coefficients[c]
    e = q[h[0]] * k[0] + q[h[1]] * k[1] + q[h[2]] * k[2] + q[h[3]] * k[3]
    length = wp.length(e)
    target = e
    if length > Real(0.0):
        target = e * (rest_curvature[c] / length)
    w = weights[c]
    base = slot_offset + 4 * c
    for j in range(4):
        slots[base + j] = target * (k[j] * w)
    d = e - target
    energy[offset + c] = Real(0.5) * w * wp.dot(d, d)


@wp.kernel
def project_attachments(
    q: wp.array(dtype=Vec3),
    vertices: wp.array(dtype=wp.int32),
    targets: wp.array(dtype=Vec3),
    weights: wp.array(dtype=Real),
    offset: int,
    slot_offset: int,
    slots: wp.array(dtype=Vec3),
    energy: wp.array(dtype=Real),
):
    c = wp.tid()
    target = targets[c]
    slots[slot_offset + c] = target * weights[c]
    d = q[vertices[c]] - target
    energy[offset + c] = Real(0.5) * weights[c] * wp.dot(d, d)
