"""The launches of contact between bodies and within one body (docs/design.md, "Contact between
bodies"): detection of the surface's vertex–triangle and edge–edge pairs through Warp BVHs (rebuilt
at each step's start, refitted at every detection), the per-vertex bounds that clamp every update
of the iterate, the contact forces the residual adds, and the step's contact summary."""

from __future__ import annotations

import numpy as np
import warp as wp

from frepd.physics.model import Model
from frepd.physics.surface_contact import ContactSurface
from frepd.solvers.pd.buffers import median_edge_length
from frepd.solvers.pd.kernels import load
from frepd.solvers.pd.launches import RecordedLaunches

# pairs closer than their gap plus this many margins go in the candidate lists (twice the reach of
# the contact's Jacobi weight); farther ones only bound the motion until the next detection
KEEP_MARGINS = 4.0
# steps between rebuilds of the BVHs (refitted at every detection in between)
REBUILD_EVERY = 16


class SurfaceContact:
    """Contact of ``model``'s contact surface (``model.contact_surface``) through ``launches``.
    ``active`` is False when the model has nothing that could touch: then the force arrays stay zero
    and every launch is skipped."""

    def __init__(self, model: Model, launches: RecordedLaunches):
        self.model, self.launches = model, launches
        t, n = model.types, model.particle_count
        self.force = wp.zeros(n, dtype=t.Vec3, device=model.device)
        self.weight = wp.zeros(n, dtype=t.Real, device=model.device)
        self.energy = wp.zeros(n, dtype=t.Real, device=model.device)
        host = ContactSurface.of(model, median_edge_length(model))
        self.host = host
        self.active = not host.empty
        if not self.active:
            return
        self.proximity = load("proximity", model.precision)
        self.detection = load("detection", model.precision)
        self.bounds = load("bounds", model.precision)
        self.forces = load("surface_forces", model.precision)
        self.surface, self._bvhs = self._upload(host)
        self.pairs = self._allocate(host)
        self.summary = wp.zeros(self.forces.SUMMARY_SIZE, dtype=t.Real, device=model.device)
        self._steps = 0

    def _array(self, values, dtype) -> wp.array:
        return wp.array(np.ascontiguousarray(values), dtype=dtype, device=self.model.device)

    def _upload(self, host) -> tuple:
        m, t = self.model, self.model.types
        s = self.proximity.Surface()
        s.vertex, s.vertex_body = self._array(host.vertices, wp.int32), self._array(host.vertex_body, wp.int32)
        index = np.full(m.particle_count, -1, np.int32)
        index[host.vertices] = np.arange(len(host.vertices))
        s.surface_index = self._array(index, wp.int32)
        s.triangle, s.triangle_body = self._array(host.triangles, wp.vec3i), self._array(host.triangle_body, wp.int32)
        s.edge, s.edge_body = self._array(host.edges, wp.vec2i), self._array(host.edge_body, wp.int32)
        s.vertex_triangle_offsets, s.vertex_triangles = (self._array(a, wp.int32) for a in host.vertex_triangles)
        s.vertex_edge_offsets, s.vertex_edges = (self._array(a, wp.int32) for a in host.vertex_edges)
        s.body_vertex_offsets, s.body_vertices = (self._array(a, wp.int32) for a in host.body_vertices)
        s.body_self, s.body_other = self._array(host.body_self, wp.int32), self._array(host.body_other, wp.int32)
        s.rest = self._array(m.internal_rest_positions - m.origin, t.Vec3)
        # the kernels measure at start + iterate; ``still`` is the zero move (the start itself)
        self.start, self.still = wp.clone(s.rest), wp.zeros(m.particle_count, dtype=t.Vec3, device=m.device)
        s.start = self.start
        s.offset, s.mass, s.diagonal = m.contact_offset, m.mass, m.diagonal
        c = host.settings
        s.thickness, s.margin, s.query = t.Real(c.thickness), t.Real(c.margin), t.Real(host.query_distance)
        s.free_slack = t.Real(host.query_distance - host.largest_gap)
        s.keep = t.Real(KEEP_MARGINS * c.margin)
        s.stiffness, s.friction, s.capacity = t.Real(c.stiffness), t.Real(c.friction), int(c.capacity)
        self.boxes = [wp.zeros(count, dtype=wp.vec3f, device=m.device)
                      for count in (len(host.triangles),) * 2 + (len(host.edges),) * 2 + (len(host.vertices),) * 2]
        self._launch_boxes(s, self.still)
        # grouped by body: a query searches only the bodies its primitive may touch
        groups = (s.triangle_body, s.edge_body, s.vertex_body)
        bvhs = [wp.Bvh(self.boxes[2 * k], self.boxes[2 * k + 1], groups=groups[k]) for k in range(3)]
        s.triangle_bvh, s.edge_bvh, s.point_bvh = (b.id for b in bvhs)
        return s, bvhs

    def _allocate(self, host):
        m, t, cap = self.model, self.model.types, host.settings.capacity
        p = self.proximity.Pairs()
        for name, count in (("vertex", len(host.vertices)), ("triangle", len(host.triangles)),
                            ("edge", len(host.edges))):
            partner = {"vertex": "triangles", "triangle": "vertices", "edge": "edges"}[name]
            setattr(p, f"{name}_{partner}", wp.zeros((count, cap), dtype=wp.int32, device=m.device))
            setattr(p, f"{name}_count", wp.zeros(count, dtype=wp.int32, device=m.device))
            setattr(p, f"{name}_slack", wp.zeros(count, dtype=t.Real, device=m.device))
            for kind in ("cross", "unlisted", "unlisted_cross"):
                setattr(p, f"{name}_{kind}", wp.zeros(count, dtype=t.Real, device=m.device))
        count = len(host.vertices)
        p.anchor, p.bound = wp.zeros(count, dtype=t.Vec3, device=m.device), wp.zeros(count, dtype=t.Real,
                                                                                    device=m.device)
        p.hits = wp.zeros(count, dtype=wp.int32, device=m.device)
        p.cross = wp.zeros(count, dtype=t.Real, device=m.device)
        bodies = len(host.bodies)
        p.body_lower, p.body_upper, p.body_shift, p.body_move = (wp.zeros(bodies, dtype=t.Vec3, device=m.device)
                                                                 for _ in range(4))
        p.body_bound = wp.zeros(bodies, dtype=t.Real, device=m.device)
        p.bound_hit, p.stale = wp.zeros(1, dtype=wp.int32, device=m.device), wp.zeros(1, dtype=wp.int32,
                                                                                      device=m.device)
        p.detections = wp.zeros(2, dtype=wp.int32, device=m.device)
        p.origin, p.moved = wp.zeros(count, dtype=t.Vec3, device=m.device), wp.zeros(count, dtype=t.Real,
                                                                                    device=m.device)
        p.moved_max = wp.zeros(1, dtype=t.Real, device=m.device)
        self._vertex_active = wp.zeros(count, dtype=wp.int32, device=m.device)
        self._vertex_clearance = wp.zeros(count, dtype=t.Real, device=m.device)
        self._vertex_overflows = wp.zeros(count, dtype=wp.int32, device=m.device)
        return p

    def _launch_boxes(self, surface, q: wp.array) -> None:
        h = self.host
        wp.launch(self.detection.primitive_boxes, max(len(h.triangles), len(h.edges), len(h.vertices)),
                  device=self.model.device, inputs=[q, surface], outputs=self.boxes)

    def maintain(self) -> None:
        """Before a step (outside its graph): every REBUILD_EVERY steps rebuild the BVHs in place
        from the boxes of the last detection, as refitting loosens them while the surface deforms."""
        if self.active:
            if self._steps % REBUILD_EVERY == 0:
                for bvh in self._bvhs:
                    bvh.rebuild()
            self._steps += 1

    # -- the step's launches --------------------------------------------------------------
    def begin(self, q_start: wp.array) -> None:
        """At a step's start from the intersection-free positions q_start (m): zero the step's
        counters, detect and set the bounds there. The step's iterates are moves from q_start."""
        if not self.active:
            return
        wp.copy(self.start, q_start)
        self.pairs.hits.zero_()
        self.pairs.detections.zero_()
        self.detect(self.still)

    def detect(self, q: wp.array) -> None:
        """Detect the pairs at iterate q (boxes, BVH refits) and set the bounds around it."""
        self._launch_boxes(self.surface, q)
        for bvh in self._bvhs:
            bvh.refit()
        self._detect(q)

    def _detect(self, q: wp.array) -> None:
        k, h, launch = self.detection, self.host, self.launches.launch
        args = [q, self.surface, self.pairs]
        launch("body boxes", self.bounds.body_boxes, len(h.bodies), inputs=args, outputs=[])
        launch("vertex-triangle pairs", k.detect_vertex_triangles, len(h.vertices), inputs=args, outputs=[])
        launch("triangle-vertex pairs", k.detect_triangle_vertices, len(h.triangles), inputs=args, outputs=[])
        launch("edge-edge pairs", k.detect_edges, len(h.edges), inputs=args, outputs=[])
        self._set_bounds(q, full=1)

    def _set_bounds(self, q: wp.array, full: int) -> None:
        bounds, h, launch = self.bounds, self.host, self.launches.launch
        args = [q, self.surface, self.pairs]
        launch(f"contact bounds {full}", bounds.set_bounds, len(h.vertices), inputs=[*args, full], outputs=[])
        launch(f"body boxes {full}", bounds.body_boxes, len(h.bodies), inputs=args, outputs=[])
        launch(f"body bounds {full}", bounds.set_body_bounds, len(h.bodies),
               inputs=[self.surface, self.pairs, self.model.types.Real(h.largest_gap)], outputs=[])

    def refresh(self, q: wp.array) -> None:
        """New bounds around iterate q from the candidate lists (no BVH query): the listed pairs
        measured at q, the others bounded by their slack at the detection less the motion since."""
        bounds, h, launch = self.bounds, self.host, self.launches.launch
        args = [q, self.surface, self.pairs]
        launch("displacement", bounds.displacement, len(h.vertices), inputs=args, outputs=[])
        launch("largest displacement", bounds.largest_displacement, 1, inputs=[self.surface, self.pairs],
               outputs=[])
        launch("vertex slacks", bounds.refresh_vertex_slacks, len(h.vertices), inputs=args, outputs=[])
        launch("triangle slacks", bounds.refresh_triangle_slacks, len(h.triangles), inputs=args, outputs=[])
        launch("edge slacks", bounds.refresh_edge_slacks, len(h.edges), inputs=args, outputs=[])
        self._set_bounds(q, full=0)

    def clamp(self, q: wp.array, redetect: bool = True) -> None:
        """Clamp iterate q to the bounds; with ``redetect``, :meth:`redetect` there."""
        if not self.active:
            return
        args = [q, self.surface, self.pairs]
        self.launches.launch("body motion", self.bounds.body_motion, len(self.host.bodies), inputs=args, outputs=[])
        self.launches.launch("contact clamp", self.bounds.clamp_to_bounds, len(self.host.vertices),
                             inputs=[q, self.model.pinned, self.surface, self.pairs], outputs=[])
        if redetect:
            self.redetect(q)

    def redetect(self, q: wp.array) -> None:
        """Where a bound held since the last detection or refresh, refresh the bounds around
        iterate q, and detect again there once the lists are stale (device-side branches)."""
        wp.capture_if(self.pairs.bound_hit, lambda: self.refresh(q))
        wp.capture_if(self.pairs.stale, lambda: self.detect(q))

    def evaluate(self, q: wp.array, dt: float) -> None:
        """The contact forces, weights and energies at iterate q (moves from the step's start)."""
        if not self.active:
            return
        self.launches.launch("contact forces", self.forces.surface_forces, len(self.host.vertices),
                             inputs=[q, self.model.types.Real(1.0 / (dt * dt)), self.surface, self.pairs],
                             outputs=[self.force, self.weight, self.energy])

    def summarize(self, q: wp.array) -> None:
        """The step's contact summary at its final positions q (m; ``summary``, read with the stats)."""
        if not self.active:
            return
        f = self.forces
        wp.copy(self.start, q)  # the next step's begin sets it again
        per_vertex = [self._vertex_active, self._vertex_clearance, self._vertex_overflows]
        wp.launch(f.vertex_summary, len(self.host.vertices), device=self.model.device,
                  inputs=[self.still, self.surface, self.pairs], outputs=per_vertex)
        wp.launch(f.summarize, 1, device=self.model.device, inputs=[self.surface, self.pairs, *per_vertex],
                  outputs=[self.summary])

    def read_summary(self) -> dict | None:
        """The step's contact summary as a dict (None when inactive): pairs within their gap and
        margin, the smallest clearance between drawn surfaces (m), bound hits, overflowing lists,
        detections and refreshes of the bounds."""
        if not self.active:
            return None
        s, f = self.summary.numpy().astype(np.float64), self.forces
        return {"pairs": int(s[f.SUMMARY_PAIRS]), "min_clearance": float(s[f.SUMMARY_CLEARANCE]),
                "bound_hits": int(s[f.SUMMARY_BOUND_HITS]), "overflows": int(s[f.SUMMARY_OVERFLOWS]),
                "detections": int(s[f.SUMMARY_DETECTIONS]), "refreshes": int(s[f.SUMMARY_REFRESHES])}
