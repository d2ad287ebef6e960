"""Affine coarse-space correction of the Jacobi-type global steps (a two-level method).

Jacobi-type iterations move a correction one element ring per iteration, so the slow global modes
of an object (its rigid motions against the ground, its lowest stretch and bending) stay
unconverged in a few dozen iterations. Per connected object, the coarse space Φ holds the 12 affine
modes of its rest shape, δ_i = C₀ + Σ_k w_k(i) C_k with w(i) = x̄_i - c (c its centre of mass), which
include the 6 rigid ones at any rotation of the object. The vertices held (pinned or by contact) are
excluded from Φ: a coarse move never drags them, they act as the constraints of the coarse problem.

Because A = (M/h² + K) ⊗ I₃, the Galerkin system Φᵀ A Φ is a 4×4 matrix per object, shared by the
three coordinates; it is summed on the device from the CSR with the current held set (no host read),
together with Φᵀ r, in one fixed-order tile reduction. The correction δ = Φ (ΦᵀAΦ)⁻¹ Φᵀ r minimises
the global step's quadratic objective over the coarse space exactly, so it never raises it.
"""

import warp as wp

from frepd.precision import scalar_types

T = scalar_types(__name__)
Real, Vec3, Vec4 = T.Real, T.Vec3, T.Vec4
Mat44 = wp.types.matrix(shape=(4, 4), dtype=Real)

COARSE_BLOCK = 64  # rows per tile of the coarse reduction (a 64 × 29 tile fits a CUDA block's shared memory)
TERMS = 29  # per vertex: Φᵀ r (4 weights × 3 coordinates), Φᵀ A Φ (4 × 4), 1 if held
# det(ΦᵀAΦ) relative to the product of its diagonal (in (0, 1] for a symmetric positive definite
# matrix, by Hadamard) below which an object's coarse system counts as singular (every vertex
# held, or the free ones nearly coplanar): it then gets no correction.
SINGULAR = 1e-10


@wp.func
def weights(w: Vec3):
    return Vec4(Real(1.0), w[0], w[1], w[2])


@wp.func
def is_free(i: int, pinned: wp.array(dtype=wp.int32), contact_state: wp.array(dtype=wp.int32)):
    return pinned[i] == 0 and contact_state[i] == 0


@wp.kernel
def coarse_terms(
    q: wp.array(dtype=Vec3),
    q_hat: wp.array(dtype=Vec3),
    offsets: wp.array(dtype=Vec3),
    row_of: wp.array(dtype=wp.int32),
    pinned: wp.array(dtype=wp.int32),
    contact_state: wp.array(dtype=wp.int32),
    mass: wp.array(dtype=Real),
    inv_dt2: Real,
    diagonal: wp.array(dtype=Real),
    row_offsets: wp.array(dtype=wp.int32),
    columns: wp.array(dtype=wp.int32),
    values: wp.array(dtype=Real),
    terms: wp.array2d(dtype=Real),
):
    """Vertex i's share of Φᵀ r and Φᵀ A Φ (zero when held) in its row of ``terms``. The residual
    is read back from the Jacobi point: r_i = (q̂_i - q_i)(m_i/h² + K_ii)."""
    i = wp.tid()
    row = row_of[i]
    if not is_free(i, pinned, contact_state):
        for k in range(TERMS - 1):
            terms[row, k] = Real(0.0)
        terms[row, TERMS - 1] = Real(1.0)
        return
    terms[row, TERMS - 1] = Real(0.0)
    wi = weights(offsets[i])
    m = mass[i] * inv_dt2
    r = (q_hat[i] - q[i]) * (m + diagonal[i])
    aw = weights(offsets[i]) * m  # row i of A W over the free vertices
    for e in range(row_offsets[i], row_offsets[i + 1]):
        j = columns[e]
        if is_free(j, pinned, contact_state):
            aw = aw + weights(offsets[j]) * values[e]
    for k in range(4):
        for a in range(3):
            terms[row, 3 * k + a] = wi[k] * r[a]
        for col in range(4):
            terms[row, 12 + 4 * k + col] = wi[k] * aw[col]


@wp.kernel
def coarse_solve(
    terms: wp.array2d(dtype=Real),
    block_offsets: wp.array(dtype=wp.int32),
    coefficients: wp.array2d(dtype=Vec3),
):
    """Object o's coarse coefficients C = (ΦᵀAΦ)⁻¹ Φᵀ r (4 Vec3: translation, then the linear part)
    from its rows of ``terms`` (blocks block_offsets[o] .. block_offsets[o + 1]), summed tile by
    tile in a fixed order. Zero when its coarse system is singular, and for an object with no held
    vertex: its rigid modes are then resisted by inertia alone, so the coarse solve would turn the
    rounding noise of r (K q ≫ M q / h² for a stiff object: in float32 at E = 1e9 many times its
    weight) into a drift; its prediction already is the inertial solution of those modes."""
    o, lane = wp.tid()
    acc = wp.tile_zeros(shape=TERMS, dtype=Real)
    for b in range(block_offsets[o], block_offsets[o + 1]):
        tile = wp.tile_load(terms, shape=(COARSE_BLOCK, TERMS), offset=(b * COARSE_BLOCK, 0))
        acc += wp.tile_sum(tile, axis=0)
    if lane != 0:
        return
    a = Mat44()
    for k in range(4):
        for col in range(4):
            a[k, col] = acc[12 + 4 * k + col]
    product = a[0, 0] * a[1, 1] * a[2, 2] * a[3, 3]
    ok = acc[TERMS - 1] > Real(0.0) and product > Real(0.0) and wp.determinant(a) > Real(SINGULAR) * product
    inverse = Mat44()
    if ok:
        inverse = wp.inverse(a)
    for k in range(4):
        c = Vec3()
        if ok:
            for col in range(4):
                c = c + Vec3(acc[3 * col], acc[3 * col + 1], acc[3 * col + 2]) * inverse[k, col]
        coefficients[o, k] = c


@wp.kernel
def coarse_move(
    offsets: wp.array(dtype=Vec3),
    object_of: wp.array(dtype=wp.int32),
    coefficients: wp.array2d(dtype=Vec3),
    pinned: wp.array(dtype=wp.int32),
    contact_state: wp.array(dtype=wp.int32),
    q: wp.array(dtype=Vec3),
    delta: wp.array(dtype=Vec3),
):
    """δ_i = Φ_i C at the free vertices (zero at the held ones), added to the iterate. Its
    predecessor stays, so the move becomes part of the Chebyshev momentum q - q⁻: shifting both
    (momentum kept as it was) let a block on a 20° incline (tests/test_friction.py) slide 12 % too
    far at 64 iterations, and 33-48 % with the correction every 2-8 iterations; this way 1.7 %."""
    i = wp.tid()
    d = Vec3()
    if is_free(i, pinned, contact_state):
        o = object_of[i]
        w = offsets[i]
        d = coefficients[o, 0] + coefficients[o, 1] * w[0] + coefficients[o, 2] * w[1] + coefficients[o, 3] * w[2]
    delta[i] = d
    q[i] = q[i] + d


@wp.kernel
def coarse_jacobi(
    delta: wp.array(dtype=Vec3),
    pinned: wp.array(dtype=wp.int32),
    contact_state: wp.array(dtype=wp.int32),
    mass: wp.array(dtype=Real),
    inv_dt2: Real,
    diagonal: wp.array(dtype=Real),
    row_offsets: wp.array(dtype=wp.int32),
    columns: wp.array(dtype=wp.int32),
    values: wp.array(dtype=Real),
    q_hat: wp.array(dtype=Vec3),
):
    """The Jacobi point of the moved iterate, q̂ + δ - D⁻¹ A δ (the residual drops by A δ; the
    local step's projections are kept until the next evaluation). Held vertices keep theirs."""
    i = wp.tid()
    if not is_free(i, pinned, contact_state):
        return
    m = mass[i] * inv_dt2
    d = delta[i]
    ad = d * m
    for e in range(row_offsets[i], row_offsets[i + 1]):
        ad = ad + delta[columns[e]] * values[e]
    q_hat[i] = q_hat[i] + d - ad / (m + diagonal[i])
