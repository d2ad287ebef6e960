"""Contact applied after the global step of every iteration, the same for every global step: a
vertex entering a collider moves to its surface (kept its ``contact_offset`` outside it: half a
shell's thickness, and the rest height of the free-form surface between the vertices) with
velocity-level Coulomb friction, and is held on it while the collider pushes it, sliding when
the tangential force leaves the friction cone (static and kinetic friction, relative to the
collider's velocity; the friction disc itself is ``friction_point`` in the residual module,
applied where the Jacobi increment is formed)."""

import warp as wp

from frepd.precision import precision_of, scalar_types, types_of
from frepd.solvers.pd.kernels import load

T = scalar_types(__name__)
combine = load("combine", precision_of(__name__))
Real, Vec3, Mat33 = T.Real, T.Vec3, T.Mat33
Contacts = load("layout", precision_of(__name__)).Contacts
# distances are measured in float64 whatever the stored precision: x_t + δ is exact there, so a
# resting vertex's distance (and the target it is held at) carries no ulp(|x|) rounding
geometry = load("collider_distance", "float64")
W = types_of("float64")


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
def point(x_start: Vec3, move: Vec3) -> W.Vec3:
    """The position x_start + move (m) in float64, where the sum of two stored values is exact."""
    return W.Vec3(x_start) + W.Vec3(move)


@wp.func
def distance_to(colliders: Colliders, c: int, x: W.Vec3, offset: Real):
    """Signed distance (m, negative inside) and outward unit normal of collider c grown by
    ``offset`` (m) at the float64 point x (:func:`point`), computed in float64
    (collider_distance.collider_distance)."""
    dist, n = geometry.collider_distance(colliders.kinds[c], W.Vec3(colliders.positions[c]),
                                         W.Mat33(colliders.rotations[c]), W.Vec3(colliders.sizes[c]),
                                         colliders.meshes[c], x, W.Real(offset))
    return Real(dist), Vec3(n)


@wp.func
def deepest(colliders: Colliders, x: W.Vec3, offset: Real):
    """Index, signed distance and normal of the collider the float64 point x lies deepest in once
    every collider is grown by ``offset`` (m) (-1 if none)."""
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
        dist, n = distance_to(colliders, c, point(q_start[i], x), contact_offset[i])
        x = x - n * dist
        p = q_previous[i]
        q_previous[i] = p + n * wp.dot(x - p, n)
        contacts.normal[i] = n
        contacts.target[i] = x
        q[i] = x
        return
    x = q[i]
    c, dist, n = deepest(colliders, point(q_start[i], x), contact_offset[i])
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
