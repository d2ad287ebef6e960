"""Model (static, on a device), State (positions, velocities) and Control (time-varying
targets): the Newton / warp.sim separation (docs/design.md, "Architecture")."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import warp as wp

from frepd.errors import FrepdInputError
from frepd.physics.colliders import ColliderKind
from frepd.physics.constraints import CONSTRAINT_KINDS, AttachmentTrack, ConstraintGroup
from frepd.physics.surface_contact import Body, ContactSettings
from frepd.precision import kernel_module, types_of
from frepd.reorder import inverse_permutation


class State:
    """Positions ``q`` (N×3, m, relative to the model's ``origin``, (3,) m float64) and velocities
    ``v`` (N×3, m/s) on the model's device, in the model's internal vertex order; ``vertex_rank``
    (N,) maps them back: the user's vertex u is internal vertex ``vertex_rank[u]``."""

    def __init__(self, q: wp.array, v: wp.array, vertex_rank: np.ndarray, origin: np.ndarray):
        self.q = q
        self.v = v
        self.vertex_rank = vertex_rank
        self.origin = origin

    def positions(self) -> np.ndarray:
        """Positions (N×3, m, float64, absolute) in the user's vertex order."""
        return self.q.numpy()[self.vertex_rank].astype(np.float64) + self.origin

    def velocities(self) -> np.ndarray:
        """Velocities (N×3, m/s, float64) in the user's vertex order."""
        return self.v.numpy()[self.vertex_rank].astype(np.float64)


class Control:
    """Time-varying inputs: targets of hard pins (N×3, only pinned rows matter) and of soft
    attachments (A×3), both in m. Set them each step or fill them from keyframes. The device
    arrays are in the model's internal order (``vertex_order``: internal vertex i is the user's
    vertex ``vertex_order[i]``) and relative to the model's ``origin``; the setters take the
    user's order and absolute positions."""

    def __init__(self, pin_targets: wp.array, attachment_targets: wp.array, vertex_order: np.ndarray, origin):
        self.pin_targets = pin_targets
        self.attachment_targets = attachment_targets
        self.vertex_order = vertex_order
        self.origin = origin

    def set_pin_targets(self, targets: np.ndarray) -> None:
        """Targets (N×3, m) of the pinned vertices, one row per vertex in the user's order."""
        self.pin_targets.assign(np.asarray(targets, dtype=np.float64)[self.vertex_order] - self.origin)

    def set_attachment_targets(self, targets: np.ndarray) -> None:
        """Targets (A×3, m) of the soft attachments, in the order they were added."""
        self.attachment_targets.assign(np.asarray(targets, dtype=np.float64).reshape(-1, 3) - self.origin)


class Model:
    """Static simulation data on one device: rest shape, masses, constraints, the constant
    matrix ``K = Σ w_c S_cᵀ A_cᵀ A_c S_c`` (CSR; the solver adds M/h²), vertex→slot
    incidences, pins and colliders. Built by :class:`frepd.physics.builder.ModelBuilder`.

    Two vertex orders. The builder may renumber the particles for memory locality: internal
    vertex i is the user's vertex ``vertex_order[i]``, and the user's vertex u is internal vertex
    ``vertex_rank[u]``. In the USER's order (the indices the model was built with): the host
    arrays ``rest_positions``, ``masses``, ``contact_offsets``, ``pinned_mask``, ``free_indices``,
    ``tets`` and ``surface_triangles`` (in the builder's element order), ``attachment_vertices``,
    the host matrices ``stiffness_matrix`` and ``system_matrix(dt)``, and everything passed to or read
    from :meth:`state`, :class:`State`'s ``positions()`` / ``velocities()``,
    :meth:`Control.set_pin_targets`, :meth:`set_pinned` and :meth:`set_attachments`. In the
    INTERNAL order: every device array (``State.q`` / ``State.v``, ``Control.pin_targets``,
    ``mass``, ``contact_offset``, ``pinned``, ``free``, the CSR, incidences and components,
    ``device_groups``), the vertex indices of ``groups`` (whose elements are sorted to follow the
    vertices; attachments keep the order they were added in), and the ``internal_*`` host arrays."""

    def __init__(
        self,
        *,
        device: str,
        precision: str,
        rest_positions: np.ndarray, masses: np.ndarray, pinned: np.ndarray, groups: list[ConstraintGroup],
        attachment_tracks: list[AttachmentTrack], gravity: np.ndarray, damping: float, colliders: dict,
        surface_triangles: np.ndarray, tets: np.ndarray, vertex_order: np.ndarray,
        contact_offsets: np.ndarray | None = None, bodies: list[Body] | None = None,
        contact: ContactSettings | None = None,
    ):
        """``rest_positions``, ``masses``, ``pinned``, ``surface_triangles``, ``tets``, ``contact_offsets``
        (N,, m: each vertex's clearance from colliders and surfaces; default 0) in the user's order;
        ``groups`` in ``vertex_order``; ``bodies`` (default: one), ``contact`` (default: on)."""
        self.device = wp.get_device(device)
        self.precision = precision
        self.types = types_of(precision)
        self.vertex_order = np.asarray(vertex_order, dtype=np.int64)
        self.vertex_rank = inverse_permutation(self.vertex_order)
        self.rest_positions = rest_positions
        # device positions are relative to the rest bounding box's centre in whole metres: float32 spacing
        # follows the object, not its distance from 0 (docs/design.md, "Precision")
        self.origin = np.round(0.5 * (rest_positions.min(axis=0) + rest_positions.max(axis=0))) if len(masses) else 0.0
        self.masses = masses
        self.contact_offsets = np.zeros(len(masses)) if contact_offsets is None else contact_offsets
        self.internal_rest_positions = rest_positions[self.vertex_order]
        self.internal_masses = masses[self.vertex_order]
        self.groups = groups
        self.attachment_tracks = attachment_tracks
        self.gravity = gravity
        self.damping = damping
        self.surface_triangles = surface_triangles
        self.tets = tets
        self.particle_count = len(rest_positions)
        self.bodies = bodies or [Body("body", range(len(masses)), range(len(surface_triangles)))]
        self.contact = contact or ContactSettings()
        self.version = 0
        self._colliders_host = colliders
        self._collider_meshes = []
        self.mass = self._array(self.internal_masses, self.types.Real)
        self.contact_offset = self._array(self.contact_offsets[self.vertex_order], self.types.Real)
        self._upload_groups()
        self._upload_colliders()
        self._pinned_host = np.zeros(self.particle_count, dtype=np.int32)
        self.set_pinned(np.flatnonzero(pinned))
        self.assemble()

    # -- device helpers -------------------------------------------------------------------
    def _array(self, values, dtype) -> wp.array:
        return wp.array(np.ascontiguousarray(values), dtype=dtype, device=self.device)

    def group(self, kind: str) -> ConstraintGroup | None:
        """The constraint group of ``kind`` ("strain", "volume", "membrane", "bending",
        "attachment"), or None when the model has none."""
        for g in self.groups:
            if g.kind == kind:
                return g
        return None

    @property
    def constraint_count(self) -> int:
        """Constraints of every group."""
        return sum(g.count for g in self.groups)

    def _upload_groups(self) -> None:
        self.device_groups = {g.kind: self._upload_group(g) for g in self.groups}
        self.fused_kinds = self._fuse_groups()

    def _fuse_groups(self) -> dict[str, str]:
        """Kind -> partner kind for every group whose partner (``ConstraintKind.fused_with``) is
        projected in the same launch; uploads the "fused_index" those launches read."""
        fused = {}
        for g in self.groups:
            partner = CONSTRAINT_KINDS[g.kind].fused_with
            other = None if partner is None else self.group(partner)
            if other is None:
                continue
            try:
                index = kernel_module("constraints", self.precision).volume_index_of(g.vertices, other.vertices)
            except ValueError:  # some partner element is not one of this group's: two launches
                continue
            self.device_groups[g.kind]["fused_index"] = self._array(index, wp.int32)
            fused[g.kind] = partner
        return fused

    def _upload_group(self, group: ConstraintGroup) -> dict[str, wp.array]:
        arrays = {"weights": self._array(group.weights, self.types.Real)}
        for name, (values, dtype) in CONSTRAINT_KINDS[group.kind].arrays.items():
            arrays[name] = self._array(values(group), getattr(self.types, dtype) if isinstance(dtype, str) else dtype)
        return arrays

    def _upload_colliders(self) -> None:
        t, c = self.types, self._colliders_host
        self.collider_count = len(c["kinds"])
        meshes = []
        for verts, faces in c["meshes"]:
            mesh = wp.Mesh(
                points=wp.array(verts, dtype=wp.vec3f, device=self.device),
                indices=wp.array(faces.reshape(-1).astype(np.int32), dtype=wp.int32, device=self.device),
                support_winding_number=True,
            )
            meshes.append(mesh)
        self._collider_meshes = meshes
        ids = np.array([meshes[m].id if m >= 0 else 0 for m in c["mesh_index"]], dtype=np.uint64)
        # host copies of the poses: set_collider_pose edits them and re-uploads in place
        self._collider_pose = {
            "positions": np.asarray(c["positions"], np.float64).reshape(-1, 3).copy(),
            "rotations": np.asarray(c["rotations"], np.float64).reshape(-1, 3, 3).copy(),
            "sizes": np.asarray(c["sizes"], np.float64).reshape(-1, 3).copy(),
            "velocities": np.zeros((self.collider_count, 3)),
        }
        self._plane_normals = self._collider_pose["sizes"].copy()  # a plane's size is its normal
        self.collider_kinds = self._array(np.asarray(c["kinds"], dtype=np.int32).reshape(-1), wp.int32)
        # relative to the origin; a mesh collider's points stay in the frame its pose places
        self.collider_positions = self._array(self._collider_pose["positions"] - self.origin, t.Vec3)
        self.collider_rotations = self._array(self._collider_pose["rotations"], t.Mat33)
        self.collider_sizes = self._array(self._collider_pose["sizes"], t.Vec3)
        self.collider_velocities = self._array(self._collider_pose["velocities"], t.Vec3)
        self.collider_frictions = self._array(np.asarray(c["frictions"], dtype=np.float64).reshape(-1), t.Real)
        self.collider_meshes = self._array(ids.reshape(-1), wp.uint64)

    def set_collider_pose(self, index: int, position, rotation=None, velocity=(0.0, 0.0, 0.0)) -> None:
        """Move collider ``index`` (in the order the builder added them) to ``position`` (m) and
        ``rotation`` (3×3, None keeps the current one); ``velocity`` (m/s) is its linear velocity,
        which friction acts relative to. The arrays are updated in place: captured graphs stay
        valid and ``version`` does not change. A plane's normal turns with the rotation (relative
        to the normal it was built with); a mesh collider is moved as a rigid body."""
        if not (isinstance(index, int | np.integer) and 0 <= index < self.collider_count):
            raise FrepdInputError(f"collider index {index!r} out of range [0, {self.collider_count})")
        pose = self._collider_pose
        p = np.asarray(position, np.float64).reshape(-1)
        v = np.asarray(velocity, np.float64).reshape(-1)
        if p.shape != (3,) or v.shape != (3,) or not (np.isfinite(p).all() and np.isfinite(v).all()):
            raise FrepdInputError("collider position and velocity must be 3 finite numbers (m, m/s)")
        if rotation is not None:
            R = np.asarray(rotation, np.float64)
            if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
                raise FrepdInputError("collider rotation must be a proper 3×3 rotation matrix")
            pose["rotations"][index] = R
            self.collider_rotations.assign(pose["rotations"])
        pose["positions"][index] = p
        pose["velocities"][index] = v
        if int(self._colliders_host["kinds"][index]) == ColliderKind.PLANE:
            pose["sizes"][index] = pose["rotations"][index] @ self._plane_normals[index]
            self.collider_sizes.assign(pose["sizes"])
        self.collider_positions.assign(pose["positions"] - self.origin)
        self.collider_velocities.assign(pose["velocities"])

    # -- pins and weights -----------------------------------------------------------------
    @property
    def pinned_mask(self) -> np.ndarray:
        """Which vertices are hard pins (N,) bool, in the user's order."""
        return self._pinned_host[self.vertex_rank].astype(bool)

    @property
    def internal_pinned_mask(self) -> np.ndarray:
        """Which vertices are hard pins (N,) bool, in the internal order."""
        return self._pinned_host.astype(bool)

    def set_pinned(self, indices) -> None:
        """Make exactly the vertices ``indices`` (user's order) hard pins (the solver refactorises)."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.particle_count):
            raise FrepdInputError(f"pin index out of range [0, {self.particle_count})")
        mask = np.zeros(self.particle_count, dtype=np.int32)
        mask[self.vertex_rank[idx]] = 1
        self._pinned_host = mask
        self.pinned = self._array(mask, wp.int32)
        self.free_indices = np.flatnonzero(mask[self.vertex_rank] == 0)
        self.free = self._array(np.flatnonzero(mask == 0).astype(np.int32), wp.int32)
        self.version += 1

    def set_weights(self, kind: str, weights) -> None:
        """Replace the PD weights of constraint group ``kind`` (M,); rebuilds the matrix."""
        g = self.group(kind)
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if g is None or w.shape != g.weights.shape or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise FrepdInputError(f"weights for '{kind}' must be {0 if g is None else g.count} finite values >= 0")
        g.weights = w
        self.device_groups[kind]["weights"] = self._array(w, self.types.Real)
        self.assemble()
        self.version += 1

    @property
    def attachment_vertices(self) -> np.ndarray:
        """The vertex (user's order) of every soft attachment (A,), in the order they were added."""
        g = self.group("attachment")
        return np.zeros(0, np.int64) if g is None else self.vertex_order[g.vertices[:, 0]]

    def set_attachments(self, vertices, weights) -> None:
        """Re-target every soft attachment: ``vertices`` (A,) global particle indices (user's order) and
        ``weights`` (A,) in N/m (>= 0; 0 switches one off), in the order they were added; A is
        the count built. Rebuilds the matrix and bumps ``version``."""
        g = self.group("attachment")
        count = 0 if g is None else g.count
        idx = np.asarray(vertices).reshape(-1)
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if idx.shape != (count,) or w.shape != (count,):
            raise FrepdInputError(f"set_attachments needs {count} vertices and {count} weights (one per attachment)")
        if count and (not np.issubdtype(idx.dtype, np.integer) or idx.min() < 0 or idx.max() >= self.particle_count):
            raise FrepdInputError(f"attachment vertices must be integers in [0, {self.particle_count})")
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise FrepdInputError("attachment weights must be finite values >= 0 (N/m)")
        if count == 0:
            return
        g.vertices = self.vertex_rank[idx.astype(np.int64)][:, None]
        g.weights = w
        self.device_groups["attachment"] = self._upload_group(g)
        self.assemble()
        self.version += 1

    # -- global matrix --------------------------------------------------------------------
    def assemble(self) -> None:
        """Build the CSR of K and the vertex→slot incidence lists on the device.

        Constraint c of a group with n vertices owns slots ``slot_offset + n·c + j``; the local
        step writes its contribution to vertex j there and the global step gathers them."""
        n = self.particle_count
        rows, cols, vals, slot_vertex = [], [], [], []
        self.slot_offsets = {}
        slot_count = 0
        for g in self.groups:
            wc = g.coefficients * g.weights[:, None, None]
            local = np.einsum("mik,mjk->mij", wc, g.coefficients)
            nv = g.vertices.shape[1]
            rows.append(np.repeat(g.vertices, nv, axis=1).reshape(-1))
            cols.append(np.tile(g.vertices, (1, nv)).reshape(-1))
            vals.append(local.reshape(-1))
            slot_vertex.append(g.vertices.reshape(-1))
            self.slot_offsets[g.kind] = slot_count
            slot_count += g.count * nv
        self.slot_count = slot_count

        def cat(parts, dtype):
            return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)

        K = sp.coo_matrix((cat(vals, np.float64), (cat(rows, np.int64), cat(cols, np.int64))), shape=(n, n))
        K = K.tocsr()
        K.sum_duplicates()
        K.sort_indices()
        self.internal_stiffness_matrix = K
        vertex_of_slot = cat(slot_vertex, np.int64)
        order = np.argsort(vertex_of_slot, kind="stable")
        inc_offsets = np.zeros(n + 1, dtype=np.int32)
        np.cumsum(np.bincount(vertex_of_slot, minlength=n), out=inc_offsets[1:])
        t = self.types
        self.inc_offsets = self._array(inc_offsets, wp.int32)
        self.inc_slot = self._array(order.astype(np.int32), wp.int32)
        self.row_offsets = self._array(K.indptr.astype(np.int32), wp.int32)
        self.columns = self._array(K.indices.astype(np.int32), wp.int32)
        self.values = self._array(K.data, t.Real)
        self.diagonal = self._array(K.diagonal(), t.Real)
        # connected components of K's graph (the solver moves each body's free vertices with its
        # held ones when it picks a step's first iterate): vertex lists per component, CSR
        count, labels = csgraph.connected_components(K, directed=False)
        component_offsets = np.zeros(count + 1, dtype=np.int32)
        np.cumsum(np.bincount(labels, minlength=count), out=component_offsets[1:])
        self.component_count = int(count)
        self.vertex_component = self._array(labels.astype(np.int32), wp.int32)
        self.component_offsets = self._array(component_offsets, wp.int32)
        self.component_vertices = self._array(np.argsort(labels, kind="stable").astype(np.int32), wp.int32)

    @property
    def stiffness_matrix(self) -> sp.csr_matrix:
        """K (float64, host) in the user's order: a permuted copy of ``internal_stiffness_matrix``
        (made on each access, unless the model kept the user's order)."""
        K = self.internal_stiffness_matrix
        if np.array_equal(self.vertex_order, np.arange(self.particle_count)):
            return K
        return K[self.vertex_rank][:, self.vertex_rank].tocsr()

    def system_matrix(self, dt: float) -> sp.csr_matrix:
        """A = K + M/h² (float64, host, all vertices) in the user's order."""
        return (self.stiffness_matrix + sp.diags(self.masses / dt**2)).tocsr()

    def internal_system_matrix(self, dt: float) -> sp.csr_matrix:
        """A = K + M/h² (float64, host, all vertices) in the internal order."""
        return (self.internal_stiffness_matrix + sp.diags(self.internal_masses / dt**2)).tocsr()

    # -- states and controls --------------------------------------------------------------
    def state(self, positions: np.ndarray | None = None, velocities: np.ndarray | None = None) -> State:
        """A State at ``positions`` (N×3 m, user's order; default: rest) with ``velocities``
        (N×3 m/s, user's order; default: zero)."""
        q = self.rest_positions if positions is None else np.asarray(positions, dtype=np.float64)
        v = np.zeros_like(self.rest_positions) if velocities is None else np.asarray(velocities, np.float64)
        if q.shape != self.rest_positions.shape or v.shape != q.shape:
            raise FrepdInputError(f"state arrays must have shape {self.rest_positions.shape}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(v))):
            raise FrepdInputError("state positions and velocities must be finite (found NaN or inf)")
        t, order = self.types, self.vertex_order
        return State(self._array(q[order] - self.origin, t.Vec3), self._array(v[order], t.Vec3), self.vertex_rank,
                     self.origin)

    def attachment_targets_at(self, time: float) -> np.ndarray:
        """Targets (A×3, m) of the soft attachments at ``time`` (s), from their keyframes."""
        g = self.group("attachment")
        targets = np.zeros((0 if g is None else g.count, 3))
        if g is not None:
            targets[:] = g.data["targets"]
        for track in self.attachment_tracks:
            targets[track.start : track.start + track.count] = track.at(time)
        return targets

    def control(self, time: float = 0.0) -> Control:
        """A Control with pins at their rest positions and attachments at their keyframes."""
        t = self.types
        return Control(
            self._array(self.internal_rest_positions - self.origin, t.Vec3),
            self._array(self.attachment_targets_at(time) - self.origin, t.Vec3),
            self.vertex_order,
            self.origin,
        )

    def update_control(self, control: Control, time: float) -> None:
        """Set the keyframed attachment targets of ``control`` to their values at ``time`` (s)."""
        if self.attachment_tracks:
            control.set_attachment_targets(self.attachment_targets_at(time))
