"""The kinds of collider, one code each: the builder stores them, the contact kernels and the
viewer read them."""

from enum import IntEnum


class ColliderKind(IntEnum):
    """A collider's kind as stored in ``Model.collider_kinds`` (int32). The size column of each:
    plane: its unit normal; sphere: (radius, 0, 0); box: its half extents (m); capsule: (radius,
    half height of the axis, 0); mesh: (query radius, 0, 0), the geometry in world space."""

    PLANE = 0
    SPHERE = 1
    BOX = 2
    CAPSULE = 3
    MESH = 4
