"""The signed distance of a point to one rigid collider (plane, sphere, box, capsule or triangle
mesh), one source for both precisions; the contact kernels compile it in float64 and evaluate it
at a vertex's start plus its move, exact in float64 (docs/design.md, "Precision")."""

import warp as wp

from frepd.physics.colliders import ColliderKind
from frepd.precision import scalar_types

T = scalar_types(__name__)
Real, Vec3, Mat33 = T.Real, T.Vec3, T.Mat33

PLANE = wp.constant(int(ColliderKind.PLANE))
SPHERE = wp.constant(int(ColliderKind.SPHERE))
BOX = wp.constant(int(ColliderKind.BOX))
CAPSULE = wp.constant(int(ColliderKind.CAPSULE))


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
def collider_distance(kind: int, position: Vec3, rotation: Mat33, size: Vec3, mesh: wp.uint64, x: Vec3,
                      offset: Real):
    """Signed distance (negative inside) and outward unit normal at x of one collider grown by
    ``offset`` (m)."""
    if kind == PLANE:
        return wp.dot(x - position, size) - offset, size
    if kind == SPHERE:
        r = x - position
        length = wp.length(r)
        n = Vec3(Real(0.0), Real(1.0), Real(0.0))
        if length > Real(0.0):
            n = r / length
        return length - size[0] - offset, n
    local = wp.transpose(rotation) * (x - position)
    if kind == BOX:
        dist, n = box_distance(local, size)
        return dist - offset, rotation * n
    if kind == CAPSULE:
        axis_point = Vec3(Real(0.0), wp.clamp(local[1], -size[1], size[1]), Real(0.0))
        r = local - axis_point
        length = wp.length(r)
        n = Vec3(Real(1.0), Real(0.0), Real(0.0))
        if length > Real(0.0):
            n = r / length
        return length - size[0] - offset, rotation * n
    # Triangle mesh (float32 Warp mesh, built in world space, moved by its pose); size[0] is the query
    # radius, searched beyond the offset too: a miss is then outside the grown mesh (distance > 0)
    xf = wp.vec3f(float(local[0]), float(local[1]), float(local[2]))
    query = wp.mesh_query_point_sign_normal(mesh, xf, float(size[0] + offset))
    if not query.result:
        return size[0], Vec3(Real(0.0), Real(1.0), Real(0.0))
    closest = wp.mesh_eval_position(mesh, query.face, query.u, query.v)
    delta = xf - closest
    gap = wp.length(delta)
    nf = wp.mesh_eval_face_normal(mesh, query.face)
    if gap > 1.0e-9:
        nf = delta / gap * query.sign
    return Real(gap * query.sign) - offset, rotation * Vec3(Real(nf[0]), Real(nf[1]), Real(nf[2]))
