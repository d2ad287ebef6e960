"""The viewer's scene nodes of the model's colliders: made once, posed from every frame."""

from __future__ import annotations

import numpy as np
import viser
import viser.transforms as vtf

from frepd.physics.colliders import ColliderKind

COLLIDER_COLOR = (150, 165, 185)


def _wxyz(rotation: np.ndarray) -> np.ndarray:
    return vtf.SO3.from_matrix(np.asarray(rotation, np.float64)).wxyz


def _plane_wxyz(normal: np.ndarray) -> np.ndarray:
    """Rotation taking +z (the normal of a viser grid in its "xy" plane) to ``normal``."""
    z = np.array([0.0, 0.0, 1.0])
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    axis = np.cross(z, n)
    if np.linalg.norm(axis) < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0]) if n[2] > 0 else np.array([0.0, 1.0, 0.0, 0.0])
    angle = np.arccos(np.clip(z @ n, -1.0, 1.0))
    return vtf.SO3.exp(axis / np.linalg.norm(axis) * angle).wxyz


def _capsule(scene: viser.SceneApi, name: str, radius: float, half: float):
    node = scene.add_frame(name, show_axes=False)
    # viser's cylinder runs along local z; the capsule's axis is local y
    scene.add_cylinder(f"{name}/body", radius=radius, height=2 * half, color=COLLIDER_COLOR,
                       wxyz=vtf.SO3.from_x_radians(-np.pi / 2).wxyz)
    for end, sign in (("top", 1.0), ("bottom", -1.0)):
        scene.add_icosphere(f"{name}/{end}", radius=radius, color=COLLIDER_COLOR, position=(0.0, sign * half, 0.0))
    return node


def add_collider_nodes(scene: viser.SceneApi, model, positions: np.ndarray) -> list:
    """One node per collider of ``model``, in the model's order, under "/colliders"; planes are
    grids 3× the extent of ``positions`` (N×3, m). Returns (kind, node, last pose) entries for
    :func:`pose_collider_nodes`."""
    kinds = model.collider_kinds.numpy()
    sizes = model.collider_sizes.numpy().astype(np.float64).reshape(-1, 3)
    meshes = iter(model._colliders_host["meshes"])
    extent = 3.0 * float((positions.max(axis=0) - positions.min(axis=0)).max())
    nodes = []
    for k, (kind, size) in enumerate(zip(kinds, sizes, strict=True)):
        name = f"/colliders/{k}"
        if kind == ColliderKind.PLANE:
            node = scene.add_grid(name, width=extent, height=extent, cell_size=extent / 30,
                                  section_size=extent / 6, plane_opacity=0.0, wxyz=_plane_wxyz(size))
        elif kind == ColliderKind.SPHERE:
            node = scene.add_icosphere(name, radius=float(size[0]), color=COLLIDER_COLOR, subdivisions=4)
        elif kind == ColliderKind.BOX:
            node = scene.add_box(name, dimensions=tuple(2.0 * size), color=COLLIDER_COLOR)
        elif kind == ColliderKind.CAPSULE:
            node = _capsule(scene, name, float(size[0]), float(size[1]))
        else:
            vertices, faces = next(meshes)
            node = scene.add_mesh_simple(name, vertices, faces, color=COLLIDER_COLOR)
        nodes.append((int(kind), node, None))
    return nodes


def pose_collider_nodes(nodes: list, positions: np.ndarray, rotations: np.ndarray) -> None:
    """Move the nodes of :func:`add_collider_nodes` to the colliders' ``positions`` (K×3, m) and
    ``rotations`` (K×3×3) where they changed."""
    for k, (kind, node, last) in enumerate(nodes):
        pose = np.concatenate([positions[k], rotations[k].reshape(-1)])
        if last is not None and np.array_equal(pose, last):
            continue
        if kind != ColliderKind.MESH:  # mesh colliders are given in world space
            node.position = positions[k]
            if kind != ColliderKind.PLANE:
                node.wxyz = _wxyz(rotations[k])
        nodes[k] = (kind, node, pose)
