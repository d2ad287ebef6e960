"""ModelBuilder: collects solids, shells, pins, attachments and colliders on the host, then
``finalize(device)`` builds the :class:`~frepd.physics.model.Model` on a device."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from frepd import reorder
from frepd.errors import FrepdInputError
from frepd.physics.colliders import ColliderKind
from frepd.physics.constraints import AttachmentTrack, ConstraintGroup
from frepd.physics.elements import hinge_coefficients, hinges_of, tet_coefficients, triangle_rest_frames
from frepd.physics.materials import Material
from frepd.physics.model import Model
from frepd.physics.surface_contact import Body, ContactSettings, check_start
from frepd.precision import check_device, check_precision, init_warp
from frepd.topology import boundary_faces, tet_rest_frames

VERTEX_ORDERS = (*reorder.METHODS, "none")  # ModelBuilder.finalize's vertex_order choices


def _finite(name: str, array: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(array)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(array.reshape(len(array), -1)), axis=1))[0])
        raise FrepdInputError(f"{name} row {bad} is not finite (NaN or inf); fix or remove it")
    return array


def _indices(name: str, elements, width: int, count: int) -> np.ndarray:
    e = np.asarray(elements)
    if e.ndim != 2 or e.shape[1] != width or not np.issubdtype(e.dtype, np.integer):
        raise FrepdInputError(f"{name} must be an integer array of shape (M, {width}), got {e.shape}")
    bad = np.flatnonzero((e < 0).any(axis=1) | (e >= count).any(axis=1))
    if bad.size:
        raise FrepdInputError(f"{name} element {int(bad[0])} refers to a vertex outside [0, {count})")
    return e.astype(np.int64)


class ModelBuilder:
    """Collects the pieces of a simulation; units are SI (m, kg, s, Pa).

    Example::

        b = ModelBuilder()
        b.add_solid(vertices, tets, Material(youngs_modulus=1e5, poisson_ratio=0.3))
        b.add_ground(height=0.0)
        model = b.finalize(device="cpu")
    """

    def __init__(self, gravity=(0.0, -9.81, 0.0), damping: float = 0.0):
        self.positions: list[np.ndarray] = []
        self.masses: list[np.ndarray] = []
        self.contact_offsets: list[np.ndarray] = []
        self._pins: list[np.ndarray] = []
        self._tets, self._tris, self._surface = [], [], []
        self.bodies: list[Body] = []
        self.contact = ContactSettings()
        self._groups: dict[str, list[dict]] = {}
        self._tracks: list[tuple[int, int, np.ndarray, np.ndarray]] = []
        self._attachment_count = 0
        self.colliders = {"kinds": [], "positions": [], "rotations": [], "sizes": [], "frictions": [],
                          "mesh_index": [], "meshes": []}
        self.set_gravity(gravity)
        self.set_damping(damping)

    # -- global settings ------------------------------------------------------------------
    def set_gravity(self, gravity) -> None:
        """Gravity (3,) in m/s² for the model to build."""
        g = np.asarray(gravity, dtype=np.float64)
        if g.shape != (3,) or not np.all(np.isfinite(g)):
            raise FrepdInputError(f"gravity must be 3 finite numbers (m/s²), got {gravity!r}")
        self.gravity = g

    def set_damping(self, damping: float) -> None:
        """Velocity damping rate (1/s): v ← v·exp(-damping·h) each step."""
        if not np.isfinite(damping) or damping < 0:
            raise FrepdInputError(f"damping must be a finite rate >= 0 (1/s), got {damping!r}")
        self.damping = float(damping)

    @property
    def particle_count(self) -> int:
        """Vertices added so far."""
        return sum(len(p) for p in self.positions)

    def _add_particles(self, vertices, name: str, contact_offset) -> tuple[np.ndarray, int]:
        """A body's particles (vertices N×3, m) with their contact offsets (m: one number or N),
        both checked before anything is added."""
        X = np.asarray(vertices, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != 3 or len(X) == 0:
            raise FrepdInputError(f"{name} vertices must be a non-empty array of shape (N, 3), got {X.shape}")
        _finite(f"{name} vertex", X)
        offsets = np.broadcast_to(_contact_offsets(name, contact_offset, len(X)), len(X)).copy()
        start = self.particle_count
        self.positions.append(X)
        self.masses.append(np.zeros(len(X)))
        self.contact_offsets.append(offsets)
        return X, start

    def _add_group(self, kind: str, vertices, coefficients, weights, **data) -> None:
        self._groups.setdefault(kind, []).append(
            {"vertices": vertices, "coefficients": coefficients, "weights": weights, **data}
        )

    def set_contact(self, settings: ContactSettings) -> None:
        """Contact between the bodies and within each (default: ``ContactSettings()``, both on)."""
        self.contact = settings

    def _add_body(self, name: str, start: int, count: int, surface: np.ndarray, contact: bool,
                  self_contact: bool) -> None:
        rows = sum(len(f) for f in self._surface)
        self._surface.append(surface)
        self.bodies.append(Body(name, range(start, start + count), range(rows, rows + len(surface)), bool(contact),
                                bool(self_contact)))

    # -- bodies ---------------------------------------------------------------------------
    def add_solid(self, vertices, tets, material: Material, name: str = "solid", contact_offset=0.0,
                  contact: bool = True, self_contact: bool = True) -> range:
        """Add a tetrahedral solid: vertices (N×3, m), tets (M×4). Winding is made positive.
        ``contact_offset`` (m, one number or one per vertex): the clearance contact keeps between
        each vertex and the colliders and other surfaces (a surface drawn beyond the vertices, e.g.
        a free-form patch's bumps). ``contact`` / ``self_contact``: whether it touches other bodies
        / itself (see :meth:`set_contact`). Returns the range of its particle indices."""
        X, start = self._add_particles(vertices, name, contact_offset)
        T = _indices(f"{name} tetrahedron", tets, 4, len(X))
        if len(T) == 0:
            raise FrepdInputError(f"{name} has no tetrahedra")
        T, volume, dm_inv, _ = tet_rest_frames(X, T, f"{name} tetrahedron")
        np.add.at(self.masses[-1], T.reshape(-1), np.repeat(material.density * volume / 4.0, 4))
        coef = tet_coefficients(dm_inv)
        glob = T + start
        self._tets.append(glob)
        self._add_body(name, start, len(X), boundary_faces(T) + start, contact, self_contact)
        self._add_group("strain", glob, coef, material.strain_weight_density * volume,
                        dm_inv=dm_inv, limits=np.tile(material.strain_limits, (len(T), 1)))
        wv = material.volume_weight_density
        if wv > 0:
            self._add_group("volume", glob, coef, wv * volume,
                            dm_inv=dm_inv, limits=np.tile(material.volume_limits, (len(T), 1)))
        return range(start, start + len(X))

    def add_solid_from_file(self, path: str | Path, material: Material, *, transform=None,
                            quality: bool = False, mesher: str = "tetgen") -> range:
        """Add a solid from a tet-mesh file (meshio) or a closed surface (tetrahedralized by
        ``mesher``); ``transform`` maps the N×3 vertices (e.g. to scale them)."""
        from frepd.io.meshes import load_solid

        vertices, tets = load_solid(path, quality=quality, mesher=mesher)
        if transform is not None:
            vertices = transform(vertices)
        return self.add_solid(vertices, tets, material, name=str(path))

    def add_shell(self, vertices, triangles, material: Material, name: str = "shell",
                  bending: bool = True, contact_offset=None, contact: bool = True, self_contact: bool = True) -> range:
        """Add a shell: vertices (N×3, m), triangles (M×3); membrane strain + hinge bending.
        ``contact_offset`` (m, one number or one per vertex) as for :meth:`add_solid`; default
        half the material's thickness, so the mid-surface stays that far from the colliders;
        ``contact`` / ``self_contact`` as for :meth:`add_solid`."""
        X, start = self._add_particles(vertices, name,
                                       0.5 * material.thickness if contact_offset is None else contact_offset)
        F = _indices(f"{name} triangle", triangles, 3, len(X))
        if len(F) == 0:
            raise FrepdInputError(f"{name} has no triangles")
        area, dm_inv = triangle_rest_frames(X, F)
        np.add.at(self.masses[-1], F.reshape(-1), np.repeat(material.density * material.thickness * area / 3, 3))
        coef = np.zeros((len(F), 3, 3))
        coef[:, 1, :2] = dm_inv[:, 0]
        coef[:, 2, :2] = dm_inv[:, 1]
        coef[:, 0, :2] = -dm_inv.sum(axis=1)
        self._tris.append(F + start)
        self._add_body(name, start, len(X), F + start, contact, self_contact)
        self._add_group("membrane", F + start, coef,
                        material.strain_weight_density * material.thickness * area,
                        dm_inv=dm_inv, limits=np.tile(material.strain_limits, (len(F), 1)))
        hinges = hinges_of(F)
        if bending and len(hinges) and material.bending_modulus > 0:
            K, areas = hinge_coefficients(X, hinges)
            rest = np.linalg.norm(np.einsum("hj,hjk->hk", K, X[hinges]), axis=1)
            hc = np.zeros((len(hinges), 4, 3))
            hc[:, :, 0] = K
            self._add_group("bending", hinges + start, hc, 3.0 * material.bending_modulus / areas, rest=rest)
        return range(start, start + len(X))

    # -- pins and attachments -------------------------------------------------------------
    def _check_vertices(self, indices, what: str) -> np.ndarray:
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        n = self.particle_count
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise FrepdInputError(f"{what} index out of range [0, {n}): {int(idx[(idx < 0) | (idx >= n)][0])}")
        return idx

    def pin(self, indices) -> None:
        """Hard-pin vertices (global indices) at their Control targets (rest by default)."""
        self._pins.append(self._check_vertices(indices, "pin"))

    def add_attachment(self, indices, stiffness: float, targets=None, keyframes=None) -> range:
        """Soft attachments of vertices to targets (weight ``stiffness`` N/m each).

        ``targets`` (A×3) default the rest positions; ``keyframes`` is a list of
        ``(time_s, targets A×3)`` interpolated linearly. Returns the attachment indices."""
        idx = self._check_vertices(indices, "attachment")
        if not np.isfinite(stiffness) or stiffness <= 0:
            raise FrepdInputError(f"attachment stiffness must be a positive finite number (N/m), got {stiffness!r}")
        rest = np.concatenate(self.positions)[idx]
        tgt = rest if targets is None else _finite("attachment target", np.asarray(targets, np.float64).reshape(-1, 3))
        if tgt.shape != rest.shape:
            raise FrepdInputError(f"attachment targets must have shape {rest.shape}, got {tgt.shape}")
        coef = np.zeros((len(idx), 1, 3))
        coef[:, 0, 0] = 1.0
        self._add_group("attachment", idx[:, None], coef, np.full(len(idx), float(stiffness)), targets=tgt)
        start = self._attachment_count
        self._attachment_count += len(idx)
        if keyframes:
            times = np.asarray([k[0] for k in keyframes], dtype=np.float64)
            frames = np.stack([np.asarray(k[1], np.float64).reshape(rest.shape) for k in keyframes])
            if np.any(np.diff(times) <= 0) or not np.all(np.isfinite(frames)):
                raise FrepdInputError("attachment keyframes need increasing times and finite targets")
            self._tracks.append((start, len(idx), times, frames))
        return range(start, start + len(idx))

    # -- colliders ------------------------------------------------------------------------
    def _add_collider(self, kind: ColliderKind, position, rotation, size, friction, mesh_index=-1) -> None:
        if not np.isfinite(friction) or friction < 0:
            raise FrepdInputError(f"collider friction must be a finite number >= 0, got {friction!r}")
        rot = np.eye(3) if rotation is None else np.asarray(rotation, np.float64).reshape(3, 3)
        if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
            raise FrepdInputError("collider rotation must be a proper rotation matrix")
        c = self.colliders
        c["kinds"].append(int(kind))
        where = np.asarray(position, np.float64).reshape(1, 3)
        c["positions"].append(_finite(f"{kind.name.lower()} position", where)[0])
        c["rotations"].append(rot)
        c["sizes"].append(np.asarray(size, np.float64))
        c["frictions"].append(float(friction))
        c["mesh_index"].append(mesh_index)

    def add_ground(self, height: float = 0.0, normal=(0.0, 1.0, 0.0), friction: float = 0.5) -> None:
        """A ground half-space {x : n·x >= height} (m) with unit ``normal`` n and Coulomb ``friction``."""
        n = np.asarray(normal, np.float64)
        if n.shape != (3,) or not np.isfinite(n).all() or np.linalg.norm(n) == 0:
            raise FrepdInputError("ground normal must be a non-zero 3-vector")
        n = n / np.linalg.norm(n)
        self._add_collider(ColliderKind.PLANE, n * height, None, n, friction)

    def add_sphere(self, center, radius: float, friction: float = 0.5) -> None:
        """A sphere collider at ``center`` (3,) m of ``radius`` (m) with Coulomb ``friction``."""
        _require_positive("sphere radius", radius)
        self._add_collider(ColliderKind.SPHERE, center, None, (radius, 0, 0), friction)

    def add_box(self, center, half_extents, rotation=None, friction: float = 0.5) -> None:
        """A box collider at ``center`` (3,) m with ``half_extents`` (3,) m, turned by ``rotation``
        (3×3, None: axis-aligned), with Coulomb ``friction``."""
        h = np.asarray(half_extents, np.float64)
        if h.shape != (3,) or not np.all(np.isfinite(h) & (h > 0)):
            raise FrepdInputError("box half_extents must be 3 positive numbers (m)")
        self._add_collider(ColliderKind.BOX, center, rotation, h, friction)

    def add_capsule(self, center, radius: float, half_height: float, rotation=None, friction: float = 0.5) -> None:
        """A capsule collider of ``radius`` (m) around the segment ±``half_height`` (m) along its
        local y axis, at ``center`` (3,) m turned by ``rotation`` (3×3, None: upright), with
        Coulomb ``friction``."""
        _require_positive("capsule radius", radius)
        _require_positive("capsule half_height", half_height)
        self._add_collider(ColliderKind.CAPSULE, center, rotation, (radius, half_height, 0), friction)

    def add_mesh_collider(self, vertices, faces, friction: float = 0.5, query_radius: float = 1.0) -> None:
        """Static closed triangle mesh (world space, m); vertices within query_radius are tested."""
        V = _finite("mesh collider vertex", np.asarray(vertices, np.float64))
        F = _indices("mesh collider triangle", faces, 3, len(V))
        _require_positive("mesh collider query_radius", query_radius)
        self.colliders["meshes"].append((V, F))
        self._add_collider(ColliderKind.MESH, (0, 0, 0), None, (query_radius, 0, 0), friction,
                           mesh_index=len(self.colliders["meshes"]) - 1)

    # -- finalize -------------------------------------------------------------------------
    def finalize(self, device: str = "cpu", precision: str = "float32", vertex_order: str = "morton") -> Model:
        """Build the Model on ``device`` ("cpu", "cuda", "cuda:0", ...) in ``precision``.

        ``vertex_order`` ("morton", "rcm" or "none"; see :mod:`frepd.reorder`) renumbers all
        particles once, for memory locality of the iteration's gathers; the model maps every
        per-vertex input and output back, so users keep the vertex indices they built with (see
        :class:`~frepd.physics.model.Model` for which arrays are in which order)."""
        check_precision(precision)
        check_device(device)
        if vertex_order not in VERTEX_ORDERS:
            raise FrepdInputError(f"unknown vertex_order '{vertex_order}'; choose one of {', '.join(VERTEX_ORDERS)}")
        if not self.positions:
            raise FrepdInputError("the model is empty: add a solid or a shell first")
        init_warp()
        X = np.concatenate(self.positions)
        masses = np.concatenate(self.masses)
        pinned = np.zeros(len(X), dtype=bool)
        for idx in self._pins:
            pinned[idx] = True
        massless = np.flatnonzero((masses <= 0) & ~pinned)
        if massless.size:
            raise FrepdInputError(
                f"vertex {int(massless[0])} belongs to no element and has no mass; remove unused vertices"
            )
        groups = []
        for kind in ("strain", "volume", "membrane", "bending", "attachment"):
            parts = self._groups.get(kind)
            if not parts:
                continue
            data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]
                    if k not in ("vertices", "coefficients", "weights")}
            groups.append(ConstraintGroup(
                kind,
                np.concatenate([p["vertices"] for p in parts]),
                np.concatenate([p["coefficients"] for p in parts]),
                np.concatenate([p["weights"] for p in parts]),
                data,
            ))
        surface = np.concatenate(self._surface) if self._surface else np.zeros((0, 3), np.int64)
        check_start(self.bodies, X, surface, self.contact)
        order = np.arange(len(X)) if vertex_order == "none" else self._reorder(X, groups, vertex_order)
        tracks = [AttachmentTrack(s, c, t, f) for s, c, t, f in self._tracks]
        return Model(
            device=device, precision=precision, rest_positions=X, masses=masses, pinned=pinned,
            groups=groups, attachment_tracks=tracks, gravity=self.gravity, damping=self.damping,
            colliders=self.colliders,
            surface_triangles=surface,
            tets=np.concatenate(self._tets) if self._tets else np.zeros((0, 4), np.int64),
            vertex_order=order, contact_offsets=np.concatenate(self.contact_offsets), bodies=self.bodies,
            contact=self.contact,
        )

    @staticmethod
    def _reorder(X: np.ndarray, groups: list[ConstraintGroup], method: str) -> np.ndarray:
        """The vertex order ``method`` of the whole model (all bodies together); renames the
        vertices of every group in place to it and sorts the elements of the element groups to
        follow it (each group's arrays permuted together; strain and volume groups on the same
        tets get the same order, so the fused strain+volume projection still applies). The
        attachments keep their order: an attachment's index is the user's. Returns the order
        (internal vertex i is the user's vertex ``order[i]``)."""
        elements = [g.vertices for g in groups if g.kind != "attachment"]
        order = reorder.vertex_order(X, elements, method)
        rank = reorder.inverse_permutation(order)
        for g in groups:
            g.vertices = rank[g.vertices]
            if g.kind == "attachment":
                continue
            e = reorder.element_order(X[order], g.vertices, method)
            g.vertices, g.coefficients, g.weights = g.vertices[e], g.coefficients[e], g.weights[e]
            g.data = {name: values[e] for name, values in g.data.items()}
        return order


def _contact_offsets(name: str, offset, count: int) -> np.ndarray:
    """``offset`` (m: one number, or ``count``, one per vertex) as checked float64 values."""
    if isinstance(offset, str | bytes | bool | np.bool_):
        raise FrepdInputError(f"{name} contact_offset must be a number of metres, got {offset!r}")
    try:
        values = np.asarray(offset, dtype=np.float64)
    except (TypeError, ValueError):
        raise FrepdInputError(f"{name} contact_offset must be a number of metres, got {offset!r}") from None
    if values.ndim > 1 or (values.ndim == 1 and len(values) != count):
        raise FrepdInputError(f"{name} contact_offset must be one number or {count} (one per vertex), "
                              f"got shape {values.shape}")
    flat = values.reshape(-1)
    bad = np.flatnonzero(~np.isfinite(flat) | (flat < 0))
    if bad.size:
        where = f" at vertex {int(bad[0])}" if values.ndim else ""
        raise FrepdInputError(f"{name} contact_offset must be finite and >= 0 (m), got {float(flat[bad[0]])!r}"
                              f"{where}")
    return values


def _require_positive(name: str, value: float) -> None:
    if not np.isfinite(value) or value <= 0:
        raise FrepdInputError(f"{name} must be a positive finite number, got {value!r}")

