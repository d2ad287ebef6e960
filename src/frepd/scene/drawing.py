"""How a scene is drawn: its camera, its ground, its colliders as meshes, and the pictures a
run of it makes."""

from __future__ import annotations

from functools import partial

from frepd.render.camera import Camera
from frepd.render.framing import framed_camera
from frepd.render.pictures import Pictures, PictureSettings, Tool, collider_mesh
from frepd.scene.handles import Handle, framing_points
from frepd.scene.motion import collider_pose


def scene_camera(scene, objects: list, handles: list[Handle], ground: float | None) -> Camera:
    """The scene's camera: its ``[camera]`` eye and target, or framed automatically on the
    world-space ``objects`` at rest, the ``handles`` at their keys, the moving colliders and the
    ``ground`` height (m; None: no ground)."""
    c = scene.camera
    if c.eye is not None:
        return Camera(tuple(c.eye), tuple(c.target), tuple(c.up), c.fov)
    tools = [collider for collider in scene.colliders if getattr(collider, "keys", None)]
    return framed_camera(framing_points(objects, handles), tools, ground, fov=c.fov, direction=c.direction)


def scene_tools(colliders) -> list[Tool]:
    """The sphere, box and capsule colliders as meshes that follow their keys."""
    tools = []
    for c in colliders:
        mesh = collider_mesh(c)
        if mesh is not None:
            tools.append(Tool(mesh[0], mesh[1], partial(collider_pose, c)))
    return tools


def run_settings(scene, ground: float | None) -> PictureSettings:
    """The picture settings a run of ``scene`` uses (its ``[render]`` table) with ``ground`` (m)."""
    r = scene.render
    return PictureSettings(r.width, r.height, r.mode, r.level, ground=ground)


def scene_pictures(scene, objects: list, object_ranges: list[range], camera: Camera, ground: float | None,
                   device: str) -> Pictures:
    """The pictures a run of ``scene`` draws of its world-space ``objects`` (particle ranges
    ``object_ranges``) with ``camera`` and the ``ground`` height (m), on ``device``."""
    return Pictures(objects, object_ranges, camera, run_settings(scene, ground), scene_tools(scene.colliders),
                    device)
