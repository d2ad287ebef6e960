"""A vertex far from the model's origin that enters a collider is put on its surface to float64
rounding, not to a unit in the last place of its float32 position (docs/design.md, "Precision"):
the contact kernel measures the distance at the step's start plus the move in float64. The
reference is the closed-form distance of each collider shape, in numpy float64."""

import numpy as np
import pytest
import warp as wp

from frepd.physics.colliders import ColliderKind
from frepd.precision import init_warp
from frepd.solvers.pd.kernels import load

START = np.array([700.3, 300.7, -500.1], dtype=np.float32)  # ulp(|x|) ~ 6e-5 m in float32
OFFSET = 2.0e-3  # m, the vertex's contact offset
DEPTH = 3.0e-4  # m the move ends inside the grown collider
GAP = OFFSET + 1.0e-3  # m from the vertex's start to the collider: a small move, so a float32 move keeps 1e-10 m
TOLERANCE = 1e-9  # m; a float32 distance at START + move is off by up to ~3e-5 m


def rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.array([[1.0, 0.0, 0.0], [0.0, c, -s],
                                                                                 [0.0, s, c]])


def distance(kind: ColliderKind, position, rot, size, x) -> float:
    """Closed-form signed distance of x to the ungrown collider (float64)."""
    if kind == ColliderKind.PLANE:
        return float(np.dot(x - position, size))
    if kind == ColliderKind.SPHERE:
        return float(np.linalg.norm(x - position) - size[0])
    local = rot.T @ (x - position)
    if kind == ColliderKind.BOX:
        d = np.abs(local) - size
        return float(np.linalg.norm(np.maximum(d, 0.0)) + min(d.max(), 0.0))
    axis = np.array([0.0, np.clip(local[1], -size[1], size[1]), 0.0])
    return float(np.linalg.norm(local - axis) - size[0])


def collider_at(kind: ColliderKind):
    """A collider (position, rotation, size; float32-representable) whose grown surface the vertex at
    START plus a small move enters by DEPTH, and that move."""
    rot = rotation(0.4).astype(np.float32).astype(np.float64)
    direction = np.array([0.3, 0.8, -0.52])
    direction /= np.linalg.norm(direction)
    x0 = START.astype(np.float64)
    if kind == ColliderKind.PLANE:
        size = direction.astype(np.float32).astype(np.float64)
        position = x0 - size * GAP
    elif kind == ColliderKind.SPHERE:  # radius 0.6
        size, position = np.array([0.6, 0.0, 0.0]), x0 - direction * (0.6 + GAP)
    elif kind == ColliderKind.BOX:  # half extents; the vertex faces the box's +z face
        size, position = np.array([0.6, 0.4, 0.5]), x0 - rot @ np.array([0.1, -0.05, 0.5 + GAP])
    else:  # capsule of radius 0.6 and half length 0.4; the vertex beside its cylinder
        size, position = np.array([0.6, 0.4, 0.0]), x0 - rot @ np.array([0.6 + GAP, 0.1, 0.0])
    position, size = (a.astype(np.float32).astype(np.float64) for a in (position, size))
    # a move that takes the vertex DEPTH inside the grown surface: along the inward normal, found
    # by finite differences of the reference distance
    gradient = np.array([distance(kind, position, rot, size, x0 + 1e-6 * e) - distance(kind, position, rot, size,
                                                                                      x0 - 1e-6 * e)
                         for e in np.eye(3)]) / 2e-6
    gradient /= np.linalg.norm(gradient)
    move = -gradient * (distance(kind, position, rot, size, x0) - OFFSET + DEPTH)
    return position, rot, size, move.astype(np.float32)


@pytest.mark.parametrize("kind", [ColliderKind.PLANE, ColliderKind.SPHERE, ColliderKind.BOX, ColliderKind.CAPSULE])
def test_a_vertex_far_from_the_origin_is_put_on_the_grown_collider(kind):
    init_warp()
    contact = load("contact", "float32")
    layout = load("layout", "float32")
    position, rot, size, move = collider_at(kind)

    def vec(a):
        return wp.array(np.asarray(a, dtype=np.float32).reshape(-1, 3), dtype=wp.vec3f, device="cpu")

    colliders = contact.Colliders()
    colliders.kinds = wp.array([int(kind)], dtype=wp.int32, device="cpu")
    colliders.positions, colliders.sizes, colliders.velocities = vec(position), vec(size), vec([0.0, 0.0, 0.0])
    colliders.rotations = wp.array(rot.astype(np.float32)[None], dtype=wp.mat33f, device="cpu")
    colliders.frictions = wp.zeros(1, dtype=wp.float32, device="cpu")
    colliders.meshes = wp.zeros(1, dtype=wp.uint64, device="cpu")
    contacts = layout.Contacts()
    contacts.state = wp.zeros(1, dtype=wp.int32, device="cpu")
    contacts.target, contacts.normal, contacts.force = vec([0, 0, 0]), vec([0, 0, 0]), vec([0, 0, 0])
    contacts.friction = wp.zeros(1, dtype=wp.float32, device="cpu")
    q, q_previous = vec(move), vec(move)
    wp.launch(contact.resolve_contacts, 1, device="cpu",
              inputs=[q, q_previous, vec(START), wp.zeros(1, dtype=wp.int32, device="cpu"), wp.float32(1 / 60),
                      colliders, wp.array([OFFSET], dtype=wp.float32, device="cpu"), contacts])
    assert contacts.state.numpy()[0] == 1  # held by the collider
    held = START.astype(np.float64) + q.numpy()[0].astype(np.float64)
    before = distance(kind, position, rot, size, START.astype(np.float64) + move.astype(np.float64)) - OFFSET
    assert before == pytest.approx(-DEPTH, abs=1e-7)
    assert abs(distance(kind, position, rot, size, held) - OFFSET) <= TOLERANCE
