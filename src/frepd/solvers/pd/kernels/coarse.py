"""Affine coarse-space correction of the Jacobi-type global steps (a two-level method).

Jacobi-type iterations move a correction one element ring per iteration, so the slow global modes
of an object (its rigid motions against the ground, its lowest stretch and bending) stay
unconverged in a few dozen iterations. Per connected object, the coarse space Φ holds the 12 affine
modes of its rest shape, δ_i = C₀ + Σ_k w_k(i) C_k with w(i) = x̄_i - c (c its centre of mass), which
include the 6 rigid ones at any rotation of the object. The vertices held (pinned or by contact) are
excluded from Φ: a coarse move never drags them, they act as the constraints of the coarse problem.

Because A = (M/h² + K) ⊗ I₃, the Galerkin system Φᵀ A Φ is a 4×4 matrix per object, shared by the
three coordinates. With W the weights [1, w(i)] of every vertex, F the free and H the held ones,
ΦᵀAΦ = W_Fᵀ A_FF W_F = W_Fᵀ (A W)_F - W_Fᵀ A_FH W_H. A W = M W / h² + K W, and K W is constant per
model (the host computes it in float64), so a free vertex adds w ⊗ (A W)_i without visiting its
neighbours; only a held vertex walks its row (its coupling to its free neighbours). Likewise the
moved residual drops by A δ = (A W)_i C at a vertex without a held neighbour. The correction
δ = Φ (ΦᵀAΦ)⁻¹ Φᵀ r minimises the global step's quadratic objective over the coarse space exactly,
so it never raises it; it is summed on the device with the current held set (no host read), per
object in a fixed order (strided over a block's lanes, then a tile reduction), so it is
deterministic.
"""

import warp as wp

from frepd.precision import scalar_types

T = scalar_types(__name__)
Real, Vec3, Vec4 = T.Real, T.Vec3, T.Vec4
Mat44 = wp.types.matrix(shape=(4, 4), dtype=Real)

COARSE_LANES = 128  # CUDA threads per object in coarse_solve (Warp's CPU blocks have one)
# Per object: Φᵀ r (4 weights × 3 coordinates), the upper triangle of ΦᵀAΦ (10), the held count.
RHS, SYSTEM, HELD, TERMS = 0, 12, 22, 23
Terms = wp.types.vector(length=TERMS, dtype=Real)
# Vertices per partial sum of a lane: Φᵀ r is a small sum of large terms of either sign, and one
# running float32 sum over thousands of vertices loses accuracy that partial sums keep
CHUNK = 64
# det(ΦᵀAΦ) relative to the product of its diagonal (in (0, 1] for a symmetric positive definite
# matrix, by Hadamard) below which an object's coarse system counts as singular (every vertex
# held, or the free ones nearly coplanar): it then gets no correction.
SINGULAR = 1e-10
# Held vertices an object needs for a correction: held at one or two, its rotations about them are
# resisted mostly by inertia in the coarse problem, and the coarse moves feed a rocking instead of
# damping it; with three or more, or none, a stiff object rests.
MIN_HELD = 3


@wp.func
def weights(w: Vec3):
    """The affine weights (1, x, y, z) of a vertex at rest coordinates w (m, about the object's centre)."""
    return Vec4(Real(1.0), w[0], w[1], w[2])


@wp.func
def is_free(i: int, pinned: wp.array(dtype=wp.int32), contact_state: wp.array(dtype=wp.int32)):
    """Whether vertex i is neither pinned nor held by a collider (it moves with the coarse modes)."""
    return pinned[i] == 0 and contact_state[i] == 0


@wp.func
def upper(k: int, col: int):
    """Index in Terms of entry (k, col), k <= col, of ΦᵀAΦ's upper triangle (row by row)."""
    return SYSTEM + 4 * k - k * (k - 1) // 2 + col - k


@wp.func
def affine(w: Vec4, c0: Vec3, c1: Vec3, c2: Vec3, c3: Vec3):
    """Σ_k w_k C_k: a move (or its image under A) from the coarse coefficients C."""
    return c0 * w[0] + c1 * w[1] + c2 * w[2] + c3 * w[3]


@wp.func
def solve_system(total: Terms, o: int, coefficients: wp.array2d(dtype=Vec3), corrected: wp.array(dtype=wp.int32)):
    """Object o's coefficients C = (ΦᵀAΦ)⁻¹ Φᵀ r from its summed terms, or zero (``corrected[o]``
    0) when the system is singular or the object is held at fewer than MIN_HELD vertices."""
    system = Mat44()
    for k in range(4):
        for col in range(k, 4):
            system[k, col] = total[upper(k, col)]
            system[col, k] = total[upper(k, col)]
    product = system[0, 0] * system[1, 1] * system[2, 2] * system[3, 3]
    ok = total[HELD] >= Real(MIN_HELD) and product > Real(0.0) and wp.determinant(system) > Real(SINGULAR) * product
    inverse = Mat44()
    if ok:
        inverse = wp.inverse(system)
    for k in range(4):
        c = Vec3()
        if ok:
            for col in range(4):
                c += Vec3(total[RHS + 3 * col], total[RHS + 3 * col + 1], total[RHS + 3 * col + 2]) * inverse[k, col]
        coefficients[o, k] = c
    corrected[o] = wp.where(ok, 1, 0)


@wp.kernel
def coarse_solve(
    q: wp.array(dtype=Vec3),
    increment: wp.array(dtype=Vec3),
    offsets: wp.array(dtype=Vec3),
    stiffness_weights: wp.array(dtype=Vec4),
    object_offsets: wp.array(dtype=wp.int32),
    object_vertices: wp.array(dtype=wp.int32),
    pinned: wp.array(dtype=wp.int32),
    contact_state: wp.array(dtype=wp.int32),
    mass: wp.array(dtype=Real),
    inv_dt2: Real,
    diagonal: wp.array(dtype=Real),
    row_offsets: wp.array(dtype=wp.int32),
    columns: wp.array(dtype=wp.int32),
    values: wp.array(dtype=Real),
    coefficients: wp.array2d(dtype=Vec3),
    corrected: wp.array(dtype=wp.int32),
    near_held: wp.array(dtype=wp.int32),
):
    """Object o's coarse coefficients C = (ΦᵀAΦ)⁻¹ Φᵀ r (4 Vec3: translation, then the linear
    part), the residual read back from the Jacobi increment: r_i = δ̂_i (m_i/h² + K_ii).
    ``stiffness_weights`` is K W (per vertex); the object's vertices are object_vertices[
    object_offsets[o] .. object_offsets[o + 1]], lane l of its block takes every block_dim-th from
    the l-th. Marks the free neighbours of held vertices in ``near_held`` (for coarse_move, which
    clears them). C is zero and ``corrected[o]`` 0 when the coarse system is singular, for an
    object held at fewer than MIN_HELD vertices, and for one with no held vertex: its rigid modes
    are then resisted by inertia alone, so the coarse
    solve would turn the rounding noise of r (K q ≫ M q / h² for a stiff object: in float32 at
    E = 1e9 many times its weight) into a drift; its prediction already is the inertial solution
    of those modes."""
    o, lane = wp.tid()
    lanes = wp.block_dim()
    end = object_offsets[o + 1]
    acc = Terms()
    for first in range(object_offsets[o] + lane, end, lanes * CHUNK):
        part = Terms()
        for v in range(first, wp.min(first + lanes * CHUNK, end), lanes):
            i = object_vertices[v]
            wi = weights(offsets[i])
            if is_free(i, pinned, contact_state):
                m = mass[i] * inv_dt2
                r = increment[i] * (m + diagonal[i])
                aw = wi * m + stiffness_weights[i]  # row i of A W
                for k in range(4):
                    for a in range(3):
                        part[RHS + 3 * k + a] += wi[k] * r[a]
                for k in range(4):
                    for col in range(k, 4):
                        part[upper(k, col)] += wi[k] * aw[col]
            else:
                coupling = Vec4()  # Σ_j A_ij w_j over the free neighbours j of the held vertex i
                for e in range(row_offsets[i], row_offsets[i + 1]):
                    j = columns[e]
                    if is_free(j, pinned, contact_state):
                        coupling += weights(offsets[j]) * values[e]
                        near_held[j] = 1
                for k in range(4):
                    for col in range(k, 4):
                        part[upper(k, col)] -= coupling[k] * wi[col]
                part[HELD] += Real(1.0)
        acc += part
    total = wp.tile_sum(wp.tile(acc, preserve_type=True))[0]
    if lane == 0:
        solve_system(total, o, coefficients, corrected)


@wp.kernel
def coarse_move(
    offsets: wp.array(dtype=Vec3),
    stiffness_weights: wp.array(dtype=Vec4),
    object_of: wp.array(dtype=wp.int32),
    coefficients: wp.array2d(dtype=Vec3),
    corrected: wp.array(dtype=wp.int32),
    pinned: wp.array(dtype=wp.int32),
    contact_state: wp.array(dtype=wp.int32),
    mass: wp.array(dtype=Real),
    inv_dt2: Real,
    diagonal: wp.array(dtype=Real),
    row_offsets: wp.array(dtype=wp.int32),
    columns: wp.array(dtype=wp.int32),
    values: wp.array(dtype=Real),
    near_held: wp.array(dtype=wp.int32),
    stride: int,
    q: wp.array(dtype=Vec3),
    increment: wp.array(dtype=Vec3),
):
    """δ_i = Φ_i C at the free vertices (zero at the held ones), added to the iterate, and the
    Jacobi increment of the moved iterate, δ̂ - D⁻¹ A δ (the residual drops by A δ; the local
    step's projections are kept until the next evaluation). A δ is (A W)_i C less the terms of the
    held neighbours, which only the vertices marked in ``near_held`` have (the mark is cleared).
    Objects without a correction (``corrected`` 0) are left alone. Thread t takes the vertices t,
    t + stride, ...: one thread per vertex on CUDA; on the CPU one thread for all, which saves Warp's
    per-thread setup.

    The predecessor of q stays, so the move becomes part of the Chebyshev momentum q - q⁻
    (shifting both, the momentum kept as it was, lets a block on an incline slide too far)."""
    for i in range(wp.tid(), q.shape[0], stride):
        if not is_free(i, pinned, contact_state):
            continue
        near = near_held[i]
        if near != 0:
            near_held[i] = 0
        o = object_of[i]
        if corrected[o] != 0:
            c0, c1, c2, c3 = coefficients[o, 0], coefficients[o, 1], coefficients[o, 2], coefficients[o, 3]
            wi = weights(offsets[i])
            m = mass[i] * inv_dt2
            d = affine(wi, c0, c1, c2, c3)
            ad = affine(wi * m + stiffness_weights[i], c0, c1, c2, c3)
            if near != 0:
                for e in range(row_offsets[i], row_offsets[i + 1]):
                    j = columns[e]
                    if not is_free(j, pinned, contact_state):
                        ad -= affine(weights(offsets[j]), c0, c1, c2, c3) * values[e]
            q[i] = q[i] + d
            increment[i] = increment[i] - ad / (m + diagonal[i])
