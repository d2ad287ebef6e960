"""Contact applied after the global step of every iteration, the same for every global step: a
vertex entering a collider moves to its surface (kept its ``contact_offset`` outside it: half a
shell's thickness, and the rest height of the free-form surface between the vertices) with
velocity-level Coulomb friction, and is held on it while the collider pushes it, sliding when
the tangential force leaves the friction cone (static and kinetic friction, relative to the
collider's velocity; the friction disc itself is ``friction_point`` in the residual module,
applied where the Jacobi increment is formed)."""

import warp as wp

from frepd.physics.colliders import ColliderKind
from frepd.precision import precision_of, scalar_types
from frepd.solvers.pd.kernels import load

T = scalar_types(__name__)
combine = load("combine", precision_of(__name__))
Real, Vec3, Mat33 = T.Real, T.Vec3, T.Mat33
Contacts = load("layout", precision_of(__name__)).Contacts

PLANE = wp.constant(int(ColliderKind.PLANE))
SPHERE = wp.constant(int(ColliderKind.SPHERE))
BOX = wp.constant(int(ColliderKind.BOX))
CAPSULE = wp.constant(int(ColliderKind.CAPSULE))


@wp.struct
class Colliders:
    """The model's colliders, one entry each (arrays the Model owns; poses updated in place)."""

    kinds: wp.array(dtype=wp.int32)
    positions: wp.array(dtype=Vec3)
    rotations: wp.array(dtype=Mat33)
    sizes: wp.array(dtype=Vec3)
    velocities: wp.array(dtype=Vec3)
    frictions: wp.array(dtype=Real)
    meshes: wp.array(dtype=wp.uint64)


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


@wp.func
def distance_to(colliders: Colliders, c: int, x: Vec3, offset: Real):
    """:func:`collider_distance` of collider c grown by ``offset``."""
    return collider_distance(colliders.kinds[c], colliders.positions[c], colliders.rotations[c], colliders.sizes[c],
                             colliders.meshes[c], x, offset)


@wp.func
def deepest(colliders: Colliders, x: Vec3, offset: Real):
    """Index, signed distance and normal of the collider x lies deepest in once every collider
    is grown by ``offset`` (m) (-1 if none)."""
    best = int(-1)
    best_dist = Real(0.0)
    best_n = Vec3()
    for c in range(colliders.kinds.shape[0]):
        dist, n = distance_to(colliders, c, x, offset)
        if dist < best_dist:
            best = c
            best_dist = dist
            best_n = n
    return best, best_dist, best_n


@wp.func
def resolve_contact(
    i: int,
    q: wp.array(dtype=Vec3),
    q_previous: wp.array(dtype=Vec3),
    q_start: wp.array(dtype=Vec3),
    pinned: wp.array(dtype=wp.int32),
    dt: Real,
    colliders: Colliders,
    contact_offset: wp.array(dtype=Real),
    contacts: Contacts,
):
    """Contact of vertex i after a global step, identical for every global step. The iterates and
    the contact's target are moves from the step's start ``q_start``; the colliders are measured at
    q_start + q.

    Vertex i keeps ``contact_offset[i]`` (m) outside every collider: depths and targets are
    measured on the collider grown by it. A free vertex inside is pushed out along the normal n
    by its depth; that changes its normal velocity by depth/h, and friction changes its
    tangential velocity relative to the collider (velocity v_c) by at most μ·depth/h
    (velocity-level Coulomb: it keeps its tangential displacement (x - q_t - h v_c)_t less at
    most μ·depth). The vertex is then held at that target: the direct and CG steps eliminate it
    like a pin (at its friction point) instead of pushing it back in.

    A held vertex moves in the global steps to its ``friction_point`` (residual module: the
    friction disc applied to the Jacobi point of its tangential residual), accelerated by the
    combine like every vertex. Here it is released when the collider no longer pushes it (normal
    force λ = -r·n <= 0, r the residual at the last evaluation); otherwise it returns to the
    surface, and its previous iterate loses its normal offset, so Chebyshev carries tangential
    momentum only. A vertex released in this step and touching again is only pushed out: its
    friction so far came from the force rule, and a second velocity-level impulse would count it
    twice.
    ``contacts``: the vertex's contact (layout.Contacts), updated here but for ``force``."""
    if pinned[i] != 0:
        return
    if contacts.state[i] > 0:
        c = contacts.state[i] - 1
        if wp.dot(contacts.force[i], contacts.normal[i]) >= Real(0.0):
            contacts.state[i] = -1
            return
        x = q[i]
        dist, n = distance_to(colliders, c, q_start[i] + x, contact_offset[i])
        x = x - n * dist
        p = q_previous[i]
        q_previous[i] = p + n * wp.dot(x - p, n)
        contacts.normal[i] = n
        contacts.target[i] = x
        q[i] = x
        return
    x = q[i]
    c, dist, n = deepest(colliders, q_start[i] + x, contact_offset[i])
    if c < 0:
        return
    depth = -dist
    x = x + n * depth
    if contacts.state[i] == 0:
        relative = x - colliders.velocities[c] * dt
        tangential = relative - n * wp.dot(relative, n)
        slide = wp.length(tangential)
        limit = colliders.frictions[c] * depth
        if slide <= limit:
            x = x - tangential
        else:
            x = x - tangential * (limit / slide)
    q[i] = x
    q_previous[i] = x
    contacts.state[i] = c + 1
    contacts.target[i] = x
    contacts.normal[i] = n
    contacts.friction[i] = colliders.frictions[c]


@wp.kernel
def resolve_contacts(
    q: wp.array(dtype=Vec3),
    q_previous: wp.array(dtype=Vec3),
    q_start: wp.array(dtype=Vec3),
    pinned: wp.array(dtype=wp.int32),
    dt: Real,
    colliders: Colliders,
    contact_offset: wp.array(dtype=Real),
    contacts: Contacts,
):
    """Contact of every vertex after a global step: :func:`resolve_contact`."""
    resolve_contact(wp.tid(), q, q_previous, q_start, pinned, dt, colliders, contact_offset, contacts)


@wp.kernel
def combine_and_resolve(
    q_previous: wp.array(dtype=Vec3),
    q: wp.array(dtype=Vec3),
    increment: wp.array(dtype=Vec3),
    best: wp.array(dtype=Vec3),
    sched: wp.array(dtype=Real),
    relax: int,
    q_start: wp.array(dtype=Vec3),
    pinned: wp.array(dtype=wp.int32),
    dt: Real,
    colliders: Colliders,
    contact_offset: wp.array(dtype=Real),
    contacts: Contacts,
):
    """combine.combine and then resolve_contact of the new iterate, in one pass over the
    vertices: both touch vertex i only. The combine writes q⁺ over q⁻; the contact acts on
    q⁺ with q as its previous iterate (the solver then swaps the two buffers' roles)."""
    i = wp.tid()
    combine.combine_vertex(i, q_previous, q, increment, best, sched, relax)
    resolve_contact(i, q_previous, q, q_start, pinned, dt, colliders, contact_offset, contacts)
