"""The twist of ``frepd bench contact`` in NVIDIA Newton: the sheet, pins and turning ends of
Newton's ``example_cloth_twist`` (its cloth, materials and VBD settings: 4 iterations, 10
substeps, self-contact margin 2 mm and gap 1.5 mm, contact buffers 64 / 128), driven the way the
example drives it (the pinned particles inactive, their positions written before every substep),
timed per frame and checked by the same float64 checker as frepd's runs."""

from __future__ import annotations

import numpy as np

from frepd.bench.contact import (
    TWIST_FPS,
    cloth_grid,
    summarize,
    surface_check,
    time_frames,
    twisted_ends,
)
from frepd.bench.peers import require_newton

VBD_ITERATIONS = 4
# Newton's example: density 0.2 kg/m², membrane Lamé parameters 1e3 N/m, its bending and damping
CLOTH = {"density": 0.2, "tri_ke": 1.0e3, "tri_ka": 1.0e3, "tri_kd": 2.0e-4, "edge_ke": 1e-3, "edge_kd": 1e-2}
SELF_CONTACT = {"particle_self_contact_margin": 0.002, "particle_self_contact_gap": 0.0015,
                "particle_vertex_contact_buffer_size": 64, "particle_edge_contact_buffer_size": 128}


class NewtonTwist:
    """Newton's twist cloth of ``vertices``² vertices on ``device``, self-contact ``contact``,
    frames of 1/60 s in ``substeps`` substeps, the ends turning at ``rate`` rad/s."""

    def __init__(self, vertices: int, contact: bool, device: str, substeps: int, rate: float):
        import warp as wp

        newton = require_newton()
        self.wp, self.rate, self.substeps = wp, rate, substeps
        self.V, self.triangles, self.pinned = cloth_grid(vertices)
        builder = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        builder.add_cloth_mesh(pos=wp.vec3(0.0, 0.0, 0.0), rot=wp.quat_identity(), scale=1.0,
                               vel=wp.vec3(0.0, 0.0, 0.0), vertices=[wp.vec3(v) for v in self.V],
                               indices=self.triangles.reshape(-1).tolist(), **CLOTH)
        builder.color()
        self.model = builder.finalize(device=device)
        self.model.soft_contact_ke, self.model.soft_contact_kd, self.model.soft_contact_mu = 1.0e3, 1.0e-1, 0.2
        flags = self.model.particle_flags.numpy()
        flags[self.pinned] &= ~int(newton.ParticleFlags.ACTIVE)
        self.model.particle_flags = wp.array(flags, device=device)
        settings = SELF_CONTACT if contact else {}
        self.solver = newton.solvers.SolverVBD(self.model, iterations=VBD_ITERATIONS,
                                               particle_enable_self_contact=contact, **settings)
        self.state, self.spare = self.model.state(), self.model.state()
        self.control = self.model.control()
        self.pipeline = newton.CollisionPipeline(self.model)
        self.contacts = self.pipeline.contacts()
        self.dt, self.time, self.contact = 1.0 / (TWIST_FPS * substeps), 0.0, contact
        self.bodies = np.zeros(len(self.triangles), np.int64)

    def step_frame(self) -> None:
        """Advance one frame as the example does (no CUDA graph); Newton reports no contact summary."""
        self.pipeline.collide(self.state, self.contacts)
        if self.contact:
            self.solver.rebuild_bvh(self.state)
        for _ in range(self.substeps):
            self.time += self.dt
            ends = twisted_ends(self.V, self.pinned, self.time, self.rate)
            for state in (self.state, self.spare):
                q = state.particle_q.numpy()
                q[self.pinned] = ends
                state.particle_q.assign(q)
            self.state.clear_forces()
            self.solver.step(self.state, self.spare, self.control, self.contacts, self.dt)
            self.state, self.spare = self.spare, self.state
        self.state.particle_q.numpy()  # waits for the device

    def check(self) -> dict:
        return surface_check(self.state.particle_q.numpy().astype(np.float64), self.triangles, self.bodies)


def run_newton_twist(vertices: int, contact: bool, frames: int, device: str, substeps: int, rate: float) -> dict:
    """One Newton row of the twist (as :func:`frepd.bench.contact.run_twist`)."""
    newton = require_newton()
    run = NewtonTwist(vertices, contact, device, substeps, rate)
    row = {"case": "twist", "solver": f"newton {newton.__version__} VBD", "vertices": len(run.V),
           "contact": contact, "triangles": len(run.triangles), "tuning_ms": None}
    row.update(time_frames(run.step_frame, run.check, frames, not run.model.device.is_cuda))
    return summarize(row, len(run.triangles), substeps, VBD_ITERATIONS)
