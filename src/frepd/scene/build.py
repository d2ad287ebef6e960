"""A scene's model in one pass: the objects and regions from the scene, then the builder calls,
then the Model with the handles' attachment slots."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from frepd.geometry.patches import PatchObject
from frepd.physics.builder import ModelBuilder
from frepd.physics.materials import Material
from frepd.physics.model import Model
from frepd.scene.handles import Handle, scene_handles
from frepd.scene.objects import build_object, named_source, region_vertices, rotation_matrix, transformed


@dataclass
class BuiltScene:
    """A scene built: the ``model``, the world-space ``objects`` and each one's particle range
    (``object_ranges``), the ``handles`` with their attachment slots, the attachment slots kept
    for grabs (``grab_slots``), the ``ground`` height (m) of a ground plane facing +y (None when
    there is none) and the ``initial_velocity`` (N×3, m/s) of every particle."""

    model: Model
    objects: list[PatchObject]
    object_ranges: list[range]
    handles: list[Handle]
    grab_slots: range
    ground: float | None
    initial_velocity: np.ndarray


def ground_height(colliders) -> float | None:
    """Height (m) of the first ground collider whose normal is +y (the one pictures draw), or None."""
    for c in colliders:
        if c.kind == "ground" and np.allclose(np.asarray(c.normal) / np.linalg.norm(c.normal), (0, 1, 0)):
            return c.height
    return None


def material(spec) -> Material:
    """The physics Material of a scene ``[objects.material]`` table."""
    fields = spec.model_dump()
    return Material(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in fields.items()})


def build_scene(scene, device: str, grab_slots: int = 0) -> BuiltScene:
    """Build ``scene`` (a validated Scene) on ``device`` with ``grab_slots`` spare attachments
    (weight 0 until grabbed)."""
    sim, where, base = scene.simulation, str(scene.path or "scene"), scene.base_dir
    objects = [build_object(spec, base, where, f"objects.{i}") for i, spec in enumerate(scene.objects)]
    pins = [[region_vertices(pin.region, obj.vertices, where, f"objects.{i}.pins.{j} ('{pin.name}')")
             for j, pin in enumerate(spec.pins)] for i, (spec, obj) in enumerate(zip(scene.objects, objects,
                                                                                    strict=True))]
    handles = scene_handles(scene, objects)
    builder = ModelBuilder(gravity=sim.gravity, damping=sim.damping)
    builder.set_contact(scene.contact.settings())
    ranges = []
    for i, (spec, obj) in enumerate(zip(scene.objects, objects, strict=True)):
        particles = obj.add_to(builder, material(spec.material), contact=spec.contact, self_contact=spec.self_contact)
        ranges.append(particles)
        for local in pins[i]:
            builder.pin(local + particles.start)
        for h in handles:
            if h.object == i:
                h.slots = builder.add_attachment(h.vertices + particles.start, h.spec.weight)
    spare = builder.add_attachment(np.zeros(grab_slots, np.int64), 1.0) if grab_slots else range(0)
    for i, collider in enumerate(scene.colliders):
        add_collider(builder, collider, base, where, f"colliders.{i}")
    model = builder.finalize(device=device, precision=sim.precision)
    velocity = np.concatenate([np.tile(np.asarray(spec.velocity, float), (len(r), 1))
                               for spec, r in zip(scene.objects, ranges, strict=True)])
    return BuiltScene(model, objects, ranges, handles, spare, ground_height(scene.colliders), velocity)


def add_collider(builder: ModelBuilder, c, base: Path, where: str, key: str) -> None:
    """Add the scene collider ``c`` (its key path ``key``; mesh sources relative to ``base``)."""
    if c.kind == "ground":
        builder.add_ground(c.height, c.normal, c.friction)
    elif c.kind == "sphere":
        builder.add_sphere(c.center, c.radius, c.friction)
    elif c.kind == "box":
        builder.add_box(c.center, c.half_extents, rotation_matrix(c.rotate_deg), c.friction)
    elif c.kind == "capsule":
        builder.add_capsule(c.center, c.radius, c.half_height, rotation_matrix(c.rotate_deg), c.friction)
    else:
        from frepd.io.meshes import load_surface

        path = Path(c.source) if Path(c.source).is_absolute() else base / c.source
        with named_source(where, f"{key}.source"):
            V, F = load_surface(path)
        V = transformed(V, c.transform)
        builder.add_mesh_collider(V, F, c.friction, query_radius=float(np.ptp(V, axis=0).max()))
