"""Contact between bodies and within one body (self-contact): its settings, the bodies a model is
made of, and the contact surface the solver detects proximity on — the boundary triangles of the
solids and the triangles of the shells whose contact is on, their edges and vertices, in the
model's internal vertex order (docs/design.md, "Contact between bodies")."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from frepd.errors import FrepdInputError

# a surface vertex may move this fraction of the smallest slack of its pairs away from its body's
# mean motion, and a body's mean motion this fraction of the smallest slack of its pairs with other
# bodies: a pair then closes by at most 4 × 0.225 = 0.9 of its slack (docs/design.md, "Contact
# between bodies")
BOUND_FRACTION = 0.225
# a pair already inside its gap keeps this fraction of its distance as its slack: the bound then
# keeps the surfaces from crossing while the contact force pushes them back out
INSIDE_SLACK = 0.1
# same-body pairs closer at rest than this many times their contact distance are neighbours on the
# surface (the geometric n-ring filter), not contacts
REST_NEIGHBOURS = 2.0


@dataclass(frozen=True)
class ContactSettings:
    """Contact between the model's bodies (``enabled``) and within each (``self_contact``); the
    per-body switches of :class:`Body` apply on top.

    ``friction``: Coulomb coefficient between bodies. ``thickness`` (m): the gap kept between two
    surfaces beyond their vertices' contact offsets (the free-form surface's reach, half a shell's
    thickness). ``margin`` (m): beyond the gap, the distance at which the contact force starts.
    ``stiffness``: the contact weight in units of the two sides' Jacobi diagonals
    (m/h² + K_ii) in series: 2 makes a contact between equal sides as stiff as either. ``capacity``:
    candidate pairs kept per primitive (more are counted as overflow)."""

    enabled: bool = True
    self_contact: bool = True
    friction: float = 0.3
    thickness: float = 2.0e-4
    margin: float = 6.0e-4
    stiffness: float = 2.0
    capacity: int = 32

    def __post_init__(self):
        for name in ("friction", "thickness", "margin", "stiffness"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value) or value < 0:
                raise FrepdInputError(f"contact {name} must be a finite number >= 0, got {value!r}")
        if self.margin <= 0 or self.stiffness <= 0:
            raise FrepdInputError("contact margin and stiffness must be > 0")
        if isinstance(self.capacity, bool) or not isinstance(self.capacity, int) or not 1 <= self.capacity <= 1024:
            raise FrepdInputError(f"contact capacity must be an integer in [1, 1024], got {self.capacity!r}")


@dataclass(frozen=True)
class Body:
    """One object of a model: its name, its particles (``vertices``, user's order), its rows of
    the model's ``surface_triangles``, and whether it touches other bodies (``contact``) and itself
    (``self_contact``)."""

    name: str
    vertices: range
    triangles: range
    contact: bool = True
    self_contact: bool = True


class ContactSurface:
    """The host arrays of the contact surface of a model (internal vertex order), or ``empty``.

    ``vertices`` (S,) the surface particles; ``triangles`` (T, 3) and ``edges`` (E, 2) particle
    indices; ``vertex_body``, ``triangle_body``, ``edge_body`` body indices; ``vertex_triangles`` /
    ``vertex_edges`` CSR (offsets, items) from surface vertex to its triangles and edges;
    ``body_self`` (B,) 1 where a body's self-contact is on; ``query_distance`` (m) the distance
    within which pairs are gathered."""

    def __init__(self, bodies: list[Body], surface_triangles: np.ndarray, vertex_rank: np.ndarray,
                 offsets: np.ndarray, settings: ContactSettings, edge_length: float):
        self.settings = settings
        self.bodies = bodies
        rows, tri_body = [], []
        for b, body in enumerate(bodies):
            if settings.enabled and (body.contact or (settings.self_contact and body.self_contact)):
                rows.append(np.arange(body.triangles.start, body.triangles.stop))
                tri_body.append(np.full(len(body.triangles), b))
        rows = np.concatenate(rows) if rows else np.zeros(0, np.int64)
        self.triangles = vertex_rank[surface_triangles[rows]].astype(np.int32).reshape(-1, 3)
        self.triangle_body = np.concatenate(tri_body).astype(np.int32) if tri_body else np.zeros(0, np.int32)
        self.body_self = np.array([int(settings.self_contact and b.self_contact) for b in bodies], np.int32)
        self.body_other = np.array([int(b.contact) for b in bodies], np.int32)
        self.vertices = np.unique(self.triangles).astype(np.int32)
        surface_index = np.full(len(vertex_rank), -1, np.int64)
        surface_index[self.vertices] = np.arange(len(self.vertices))
        body_of = np.zeros(len(vertex_rank), np.int32)
        for b, body in enumerate(bodies):
            body_of[vertex_rank[np.arange(body.vertices.start, body.vertices.stop)]] = b
        self.vertex_body = body_of[self.vertices]
        self.body_vertices = _csr(self.vertex_body.astype(np.int64), np.arange(len(self.vertices)), len(bodies))
        pairs = np.sort(self.triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        self.edges = np.unique(pairs, axis=0).astype(np.int32).reshape(-1, 2)
        self.edge_body = body_of[self.edges[:, 0]] if len(self.edges) else np.zeros(0, np.int32)
        tri_ids = np.repeat(np.arange(len(self.triangles)), 3)
        self.vertex_triangles = _csr(surface_index[self.triangles.reshape(-1)], tri_ids, len(self.vertices))
        edge_ids = np.repeat(np.arange(len(self.edges)), 2)
        self.vertex_edges = _csr(surface_index[self.edges.reshape(-1)], edge_ids, len(self.vertices))
        reach = float(offsets[self.vertices].max()) if len(self.vertices) else 0.0
        self.largest_gap = 2.0 * reach + settings.thickness
        # pairs are gathered out to the largest gap and twice the margin, plus room for the bounds (a
        # vertex with no pair within this distance moves a fraction of what is left beyond the gap)
        self.query_distance = self.largest_gap + 2.0 * settings.margin + max(4.0 * settings.margin, 0.1 * edge_length)

    @classmethod
    def of(cls, model, edge_length: float) -> ContactSurface:
        """The contact surface of a Model's bodies (internal order); ``edge_length`` (m) a typical edge."""
        return cls(model.bodies, model.surface_triangles, model.vertex_rank, model.contact_offsets[model.vertex_order],
                   model.contact, edge_length)

    @property
    def empty(self) -> bool:
        """Whether there is nothing to detect: no contact surface, or nothing it could touch."""
        if not len(self.triangles):
            return True
        bodies = np.unique(self.triangle_body)
        touching = self.body_other[bodies].sum() >= 2
        return not (touching or self.body_self[bodies].any())


def _csr(keys: np.ndarray, items: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """(offsets (count+1,), items sorted by key) of the pairs (keys[i], items[i])."""
    order = np.argsort(keys, kind="stable")
    offsets = np.zeros(count + 1, np.int32)
    np.cumsum(np.bincount(keys, minlength=count), out=offsets[1:])
    return offsets, items[order].astype(np.int32)



def check_start(bodies: list[Body], positions: np.ndarray, surface_triangles: np.ndarray,
                settings: ContactSettings) -> None:
    """Raise FrepdInputError, naming the two bodies and a point, when bodies whose contact is on
    intersect (or one lies inside another, or one crosses itself with self-contact on) at
    ``positions`` (N×3 m): the contact's guarantee needs an intersection-free start."""
    from frepd.intersections import first_intersection

    touching = [b for b in bodies if settings.enabled and (b.contact or (settings.self_contact and b.self_contact))]
    if not touching or (len(touching) == 1 and not (settings.self_contact and touching[0].self_contact)):
        return
    rows = np.concatenate([np.arange(b.triangles.start, b.triangles.stop) for b in touching])
    owner = np.concatenate([np.full(len(b.triangles), k) for k, b in enumerate(touching)])
    found = first_intersection(positions, surface_triangles[rows], owner, [b.name for b in touching])
    if found is None:
        return
    a, b, point = found
    where = f"near ({point[0]:.4g}, {point[1]:.4g}, {point[2]:.4g}) m"
    if a == b:
        raise FrepdInputError(f"object '{a}' crosses itself at the start, {where}: fix its mesh, or turn its "
                              "self_contact off")
    raise FrepdInputError(f"objects '{a}' and '{b}' intersect at the start, {where}: move them apart (contact "
                          "needs an intersection-free start), or turn contact off for one of them")
