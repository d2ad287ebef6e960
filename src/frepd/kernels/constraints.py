"""Local step of Projective Dynamics: every constraint projects its current configuration
onto its constraint set, independently, and writes the projection to its own slot.

A constraint c reads ``A_c S_c q = Σ_j x_j c_jᵀ`` (a 3xk matrix, k <= 3) and stores the target
``p_c`` as the columns of a 3x3 matrix in ``proj[offset + c]`` together with its energy
``w_c/2 ‖A_c S_c q - p_c‖²`` in ``energy[offset + c]``. No atomics: results are deterministic.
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
    proj: wp.array(dtype=Mat33),
    energy: wp.array(dtype=Real),
):
    c = wp.tid()
    G = tet_gradient(q, tets[c], dm_inv[c])
    lim = limits[c]
    P = G
    if mode == STRAIN:
        P = polar.project_strain(G, lim[0], lim[1])
    else:
        P = polar.project_volume(G, lim[0], lim[1])
    proj[offset + c] = P
    d = G - P
    energy[offset + c] = Real(0.5) * weights[c] * wp.ddot(d, d)


@wp.kernel
def project_triangles(
    q: wp.array(dtype=Vec3),
    tris: wp.array(dtype=wp.vec3i),
    dm_inv: wp.array(dtype=Mat22),
    weights: wp.array(dtype=Real),
    limits: wp.array(dtype=Vec2),
    offset: int,
    proj: wp.array(dtype=Mat33),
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
    proj[offset + c] = wp.matrix_from_cols(t0, t1, Vec3())
    d0 = g0 - t0
    d1 = g1 - t1
    energy[offset + c] = Real(0.5) * weights[c] * (wp.dot(d0, d0) + wp.dot(d1, d1))


@wp.kernel
def project_hinges(
    q: wp.array(dtype=Vec3),
    hinges: wp.array(dtype=wp.vec4i),
    coefficients: wp.array(dtype=Vec4),
    rest_curvature: wp.array(dtype=Real),
    weights: wp.array(dtype=Real),
    offset: int,
    proj: wp.array(dtype=Mat33),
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
    proj[offset + c] = wp.matrix_from_cols(target, Vec3(), Vec3())
    d = e - target
    energy[offset + c] = Real(0.5) * weights[c] * wp.dot(d, d)


@wp.kernel
def project_attachments(
    q: wp.array(dtype=Vec3),
    vertices: wp.array(dtype=wp.int32),
    targets: wp.array(dtype=Vec3),
    weights: wp.array(dtype=Real),
    offset: int,
    proj: wp.array(dtype=Mat33),
    energy: wp.array(dtype=Real),
):
    c = wp.tid()
    target = targets[c]
    proj[offset + c] = wp.matrix_from_cols(target, Vec3(), Vec3())
    d = q[vertices[c]] - target
    energy[offset + c] = Real(0.5) * weights[c] * wp.dot(d, d)
