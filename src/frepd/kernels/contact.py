"""Contact as a projection applied after every iteration: vertices inside a collider move to
its surface; Coulomb friction removes tangential motion of the step up to μ·depth."""

import warp as wp

from frepd.precision import scalar_types

T = scalar_types(__name__)
Real, Vec3, Mat33 = T.Real, T.Vec3, T.Mat33

PLANE = wp.constant(0)
SPHERE = wp.constant(1)
BOX = wp.constant(2)
CAPSULE = wp.constant(3)
MESH = wp.constant(4)


@wp.func
def box_distance(p: Vec3, half: Vec3):
    """Signed distance and outward normal of an axis-aligned box centred at the origin."""
    d = Vec3(wp.abs(p[0]) - half[0], wp.abs(p[1]) - half[1], wp.abs(p[2]) - half[2])
    outside = Vec3(wp.max(d[0], Real(0.0)), wp.max(d[1], Real(0.0)), wp.max(d[2], Real(0.0)))
    out_len = wp.length(outside)
    sgn = Vec3(wp.sign(p[0]), wp.sign(p[1]), wp.sign(p[2]))
    if out_len > Real(0.0):
        return out_len, wp.normalize(wp.cw_mul(outside, sgn))
    k = int(0)
    if d[1] > d[k]:
        k = 1
    if d[2] > d[k]:
        k = 2
    n = Vec3()
    n[k] = sgn[k]
    if n[k] == Real(0.0):
        n[k] = Real(1.0)
    return d[k], n


@wp.func
def collider_distance(kind: int, position: Vec3, rotation: Mat33, size: Vec3, mesh: wp.uint64, x: Vec3):
    """Signed distance (negative inside) and outward unit normal of one collider at x."""
    if kind == PLANE:
        return wp.dot(x - position, size), size
    if kind == SPHERE:
        r = x - position
        length = wp.length(r)
        n = Vec3(Real(0.0), Real(1.0), Real(0.0))
        if length > Real(0.0):
            n = r / length
        return length - size[0], n
    local = wp.transpose(rotation) * (x - position)
    if kind == BOX:
        dist, n = box_distance(local, size)
        return dist, rotation * n
    if kind == CAPSULE:
        axis_point = Vec3(Real(0.0), wp.clamp(local[1], -size[1], size[1]), Real(0.0))
        r = local - axis_point
        length = wp.length(r)
        n = Vec3(Real(1.0), Real(0.0), Real(0.0))
        if length > Real(0.0):
            n = r / length
        return length - size[0], rotation * n
    # Static triangle mesh (float32 Warp mesh in world space); size[0] is the query radius.
    xf = wp.vec3f(float(x[0]), float(x[1]), float(x[2]))
    query = wp.mesh_query_point_sign_normal(mesh, xf, float(size[0]))
    if not query.result:
        return size[0], Vec3(Real(0.0), Real(1.0), Real(0.0))
    closest = wp.mesh_eval_position(mesh, query.face, query.u, query.v)
    delta = xf - closest
    gap = wp.length(delta)
    nf = wp.mesh_eval_face_normal(mesh, query.face)
    if gap > 1.0e-9:
        nf = delta / gap * query.sign
    return Real(gap * query.sign), Vec3(Real(nf[0]), Real(nf[1]), Real(nf[2]))


@wp.kernel
def resolve_contacts(
    q: wp.array(dtype=Vec3),
    q_previous: wp.array(dtype=Vec3),
    q_start: wp.array(dtype=Vec3),
    pinned: wp.array(dtype=wp.int32),
    kinds: wp.array(dtype=wp.int32),
    positions: wp.array(dtype=Vec3),
    rotations: wp.array(dtype=Mat33),
    sizes: wp.array(dtype=Vec3),
    frictions: wp.array(dtype=Real),
    meshes: wp.array(dtype=wp.uint64),
    hold: int,
    contact_free: wp.array(dtype=Vec3),
    contact_state: wp.array(dtype=wp.int32),
    contact_target: wp.array(dtype=Vec3),
):
    """Project vertex i out of every collider (with friction against its motion this step).

    With ``hold`` (the Jacobi-type steps) a corrected vertex is then held at that position for
    the step, like a pin: the global step solves its neighbours against it instead of pushing it
    back in, which would flatten and invert the elements in contact; it is released as soon as
    its unconstrained Jacobi point ``contact_free`` lies outside every collider (lift-off). Its
    previous iterate is overwritten too, so the Chebyshev update carries no momentum from the
    correction."""
    i = wp.tid()
    if pinned[i] != 0:
        return
    if contact_state[i] != 0:
        # release a held vertex once the global step would pull it out of every collider
        outside = bool(True)
        for c in range(kinds.shape[0]):
            dist, n = collider_distance(kinds[c], positions[c], rotations[c], sizes[c], meshes[c], contact_free[i])
            if dist < Real(0.0):
                outside = False
        if outside:
            contact_state[i] = 0
        return
    x = q[i]
    touched = bool(False)
    for c in range(kinds.shape[0]):
        dist, n = collider_distance(kinds[c], positions[c], rotations[c], sizes[c], meshes[c], x)
        if dist < Real(0.0):
            touched = True
            depth = -dist
            x = x + n * depth
            step = x - q_start[i]
            tangential = step - n * wp.dot(step, n)
            slide = wp.length(tangential)
            limit = frictions[c] * depth
            if slide <= limit:
                x = x - tangential
            else:
                x = x - tangential * (limit / slide)
    q[i] = x
    if touched:
        q_previous[i] = x
        if hold != 0:
            contact_state[i] = 1
            contact_target[i] = x
