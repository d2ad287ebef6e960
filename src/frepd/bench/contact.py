"""``frepd bench contact``: what contact between bodies and self-contact cost per frame, and
whether they keep the surfaces apart (docs/design.md, "Contact").

Two cases, each run with contact on and off on the same machine:

* ``pile``: N spot cows (the bundled ``spot_tets.vtk``, 0.3 m long, 300 kPa) stacked in layers
  a few mm apart and dropped onto the ground, frames of 1/30 s in 2 steps.
* ``twist``: the cloth of NVIDIA Newton's ``example_cloth_twist`` — a 1.5 m × 1 m sheet, 50 × 50
  vertices, whose two short edges are pinned and turned in opposite directions about the sheet's
  long axis, so that it twists into a rope pressed onto itself; frames of 1/60 s in 10 steps,
  no gravity, self-contact on. With ``newton`` installed, the same sheet also runs in Newton's
  VBD with its self-contact (:mod:`frepd.bench.contact_newton`).

Every frame is timed (wall clock and, on the CPU device, process CPU time) after one warm-up
frame (which compiles the kernels) and its surface is checked by the independent float64
checker :mod:`frepd.intersections`: intersecting triangle pairs between bodies and within one, and
for the pile the smallest distance between two bodies. Timings exclude the checks.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from importlib import resources

import numpy as np

from frepd.bench import machine_description
from frepd.bench.scale import run_context
from frepd.errors import FrepdInputError
from frepd.intersections import first_intersection, intersections_by_body, smallest_distance
from frepd.io.meshes import load_solid
from frepd.physics.builder import ModelBuilder
from frepd.physics.materials import Material
from frepd.physics.surface_contact import ContactSettings
from frepd.run import frame_contact
from frepd.solvers.pd import PDSolver
from frepd.topology import boundary_faces

COW_SIZE = 0.3  # m, the longest side of each cow's box
COW_GAP = 0.001  # m, between the boxes of the cows of a layer, and under the bottom layer, at t = 0
SETTLE_CLEARANCE = 0.002  # m, between an upper cow's vertices and the highest below them at t = 0
COW_MATERIAL = Material(youngs_modulus=3e5, poisson_ratio=0.3, density=1000.0)
PILE_FPS, PILE_SUBSTEPS = 30, 2
# the cloth of Newton's example: 1.5 m × 1 m (its square_cloth.usd, scaled by 0.01), 0.2 kg/m²,
# membrane Lamé parameters 1e3 N/m (here E·t = 2.6e3 N/m, ν = 0.3, 1 mm thick), ends turning at
# π/3 rad/s each in opposite directions
CLOTH_LENGTH, CLOTH_WIDTH, CLOTH_VERTICES = 1.5, 1.0, 50
CLOTH_MATERIAL = Material(youngs_modulus=2.6e6, poisson_ratio=0.3, density=200.0, thickness=1e-3)
TWIST_FPS, TWIST_SUBSTEPS, TWIST_RATE = 60, 10, np.pi / 3
ITERATIONS, METHOD = 64, "chebyshev"
DISTANCE_REACH = 0.01  # m: the smallest distance between bodies is measured among pairs this near


def cow_mesh() -> tuple[np.ndarray, np.ndarray]:
    """The bundled spot tet mesh centred at the origin, COW_SIZE long: (vertices N×3 m, tets M×4)."""
    V, T = load_solid(str(resources.files("frepd") / "data" / "spot_tets.vtk"))
    V = np.asarray(V, dtype=np.float64)
    lo, hi = V.min(axis=0), V.max(axis=0)
    return (V - 0.5 * (lo + hi)) * (COW_SIZE / float((hi - lo).max())), np.asarray(T)


def pile_placements(count: int, V: np.ndarray, surface: np.ndarray) -> list[np.ndarray]:
    """The vertices of ``count`` cows (each ``V``, of boundary triangles ``surface``, turned and
    moved): layers of up to 4 (2 for 4 cows, 1 for 2), each layer turned 90° about the vertical
    from the one below and shifted by a quarter of a cow, so that upper cows land across lower
    ones; COW_GAP between the boxes of a layer and under the bottom one, each upper cow lowered
    to about SETTLE_CLEARANCE above the layers below (at least COW_GAP between surfaces)."""
    per_layer = min(4, max(1, count // 2))
    turn = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # 90° about y
    placed, below, floor = [], np.zeros((0, 3)), 0.0
    for layer in range((count + per_layer - 1) // per_layer):
        W = V @ turn.T if layer % 2 else V
        size = W.max(axis=0) - W.min(axis=0)
        centre = np.array([1.0, 0.0, 1.0]) if per_layer == 4 else np.array([0.5 * (per_layer - 1), 0.0, 0.0])
        layer_cows = []
        for k in range(min(per_layer, count - len(placed))):
            offset = (np.array([k % 2, 0, k // 2]) - centre) * (size + COW_GAP) + 0.25 * size * (layer % 2)
            offset[1] = floor + COW_GAP - W[:, 1].min()
            layer_cows.append(_settled(W + offset, below, surface))
        placed += layer_cows
        below = np.concatenate([below, *layer_cows])
        floor = float(below[:, 1].max())
    return placed


def _settled(W: np.ndarray, below: np.ndarray, surface: np.ndarray, cell: float = 0.005) -> np.ndarray:
    """W lowered until its vertices are SETTLE_CLEARANCE above the highest of ``below`` in the
    columns of ``cell`` (m) they share, then raised by SETTLE_CLEARANCE until its ``surface``
    (triangles of W, which ``below`` repeats cow by cow) lies at least COW_GAP from ``below``'s
    (checked in float64); W itself if no column is shared."""
    if not len(below):
        return W
    keys, inverse = np.unique(np.floor(below[:, [0, 2]] / cell).astype(np.int64), axis=0, return_inverse=True)
    top = np.full(len(keys), -np.inf)
    np.maximum.at(top, inverse.reshape(-1), below[:, 1])
    index = {tuple(k): i for i, k in enumerate(keys)}
    shared = [y - top[index[k]] for k, y in zip(map(tuple, np.floor(W[:, [0, 2]] / cell).astype(np.int64)),
                                                 W[:, 1], strict=True) if k in index]
    if not shared:
        return W
    W = W - np.array([0.0, max(0.0, min(shared) - SETTLE_CLEARANCE), 0.0])
    n = len(W)
    triangles = np.concatenate([surface] + [surface + n * (k + 1) for k in range(len(below) // n)])
    bodies = np.repeat(np.arange(len(triangles) // len(surface)) > 0, len(surface)).astype(np.int64)
    while smallest_distance(np.concatenate([W, below]), triangles, bodies, COW_GAP)[0] < COW_GAP:
        W = W + np.array([0.0, SETTLE_CLEARANCE, 0.0])
    return W


def build_pile(count: int, contact: bool, device: str, precision: str):
    """(model, names) of ``count`` cows over the ground, contact between them ``contact``. Raises
    FrepdInputError if the start state intersects (checked in float64)."""
    V, T = cow_mesh()
    builder = ModelBuilder(gravity=(0.0, -9.81, 0.0))
    builder.set_contact(ContactSettings(enabled=contact, self_contact=False))
    names = [f"cow{k}" for k in range(count)]
    for name, W in zip(names, pile_placements(count, V, boundary_faces(T)), strict=True):
        builder.add_solid(W, T, COW_MATERIAL, name=name, contact=contact, self_contact=False)
    builder.add_ground(0.0, friction=0.5)
    model = builder.finalize(device=device, precision=precision)
    found = first_intersection(model.rest_positions, model.surface_triangles, triangle_bodies(model), names)
    if found is not None:
        raise FrepdInputError(f"the pile of {count} cows starts with {found[0]} meeting {found[1]}")
    return model


def cloth_grid(vertices: int = CLOTH_VERTICES) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Newton's twist cloth: (vertices n²×3 m in the x = 0 plane, long side along y; triangles
    2(n-1)²×3 as in its square_cloth.usd; the pinned vertices, the two short edges)."""
    n = vertices
    y, z = np.meshgrid(np.linspace(-0.5, 0.5, n) * CLOTH_LENGTH, np.linspace(-0.5, 0.5, n) * CLOTH_WIDTH)
    V = np.stack([np.zeros(n * n), y.ravel(), z.ravel()], axis=1)  # vertex i + n j: column i, row j
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1))
    a = (i + n * j).ravel()
    F = np.concatenate([np.stack([a, a + n + 1, a + 1], 1), np.stack([a, a + n, a + n + 1], 1)])
    return V, F.reshape(2, -1, 3).transpose(1, 0, 2).reshape(-1, 3), np.concatenate([np.arange(n) * n + n - 1,
                                                                                     np.arange(n) * n])


def twisted_ends(V: np.ndarray, pinned: np.ndarray, t: float, rate: float) -> np.ndarray:
    """The pinned vertices' positions (len(pinned)×3 m) at time t (s): the end at y > 0 turned by
    -rate·t about the y axis, the one at y < 0 by +rate·t."""
    P = V[pinned]
    angle = np.where(P[:, 1] > 0, -rate * t, rate * t)
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * P[:, 0] + s * P[:, 2], P[:, 1], -s * P[:, 0] + c * P[:, 2]], axis=1)


def build_twist(vertices: int, contact: bool, device: str, precision: str):
    """(model, rest vertices, pinned indices) of the twist cloth, self-contact ``contact``."""
    V, F, pinned = cloth_grid(vertices)
    builder = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    builder.set_contact(ContactSettings(enabled=contact, self_contact=contact))
    builder.add_shell(V, F, CLOTH_MATERIAL, name="cloth", contact=contact, self_contact=contact)
    builder.pin(pinned)
    return builder.finalize(device=device, precision=precision), V, pinned


def triangle_bodies(model) -> np.ndarray:
    """The body index of each row of ``model.surface_triangles``."""
    bodies = np.zeros(len(model.surface_triangles), np.int64)
    for b, body in enumerate(model.bodies):
        bodies[body.triangles.start:body.triangles.stop] = b
    return bodies


def surface_check(q: np.ndarray, triangles: np.ndarray, bodies: np.ndarray) -> dict:
    """The float64 checks of the surface ``triangles`` at positions q (m): intersecting pairs
    between bodies and within one, and (several bodies) the smallest distance between two (m,
    0 where they intersect, None when none is within DISTANCE_REACH)."""
    between, within = intersections_by_body(q, triangles, bodies)
    out = {"intersections_between": int(len(between)), "intersections_self": int(len(within))}
    if bodies.max() > 0:
        d, _ = smallest_distance(q, triangles, bodies, DISTANCE_REACH)
        out["smallest_distance_m"] = None if np.isinf(d) else d
    return out


def time_frames(step_frame: Callable[[], dict | None], check: Callable[[], dict], frames: int,
                cpu_clock: bool) -> dict:
    """Run one warm-up frame and ``frames`` measured ones of ``step_frame`` (returns the frame's
    contact summary), each followed by ``check`` (untimed). Returns the per-frame records and the
    medians (ms) of the measured frames and (``late_ms_per_frame``, process CPU time on the CPU)
    of their last third, where the twist presses hardest on itself."""
    records = []
    for frame in range(1 + frames):
        t0, c0 = time.perf_counter(), time.process_time()
        contact = step_frame()
        t1, c1 = time.perf_counter(), time.process_time()
        records.append({"frame": frame, "ms": 1e3 * (t1 - t0), "cpu_ms": 1e3 * (c1 - c0) if cpu_clock else None,
                        "contact": contact, **check()})
    measured, late = records[1:], records[1 + 2 * frames // 3:]
    clock = "cpu_ms" if cpu_clock else "ms"
    return {"first_frame_ms": records[0]["ms"], "ms_per_frame": float(np.median([r["ms"] for r in measured])),
            "cpu_ms_per_frame": float(np.median([r["cpu_ms"] for r in measured])) if cpu_clock else None,
            "late_ms_per_frame": float(np.median([r[clock] for r in late])), "frames": records}


def summarize(run: dict, tets_or_triangles: int, steps: int, iterations: int) -> dict:
    """Add the per-element cost (µs per element per frame, ns per element-iteration) and the
    frames' worst contact and intersection numbers to ``run``."""
    ms = run["cpu_ms_per_frame"] or run["ms_per_frame"]
    frames = run["frames"][1:]
    contact = [r["contact"] for r in frames if r["contact"] is not None]
    run.update({
        "us_per_element_frame": 1e3 * ms / tets_or_triangles,
        "ns_per_element_iteration": 1e6 * ms / (tets_or_triangles * steps * iterations),
        "max_pairs": max((c["pairs"] for c in contact), default=None),
        "detections_per_frame": float(np.median([c["detections"] for c in contact])) if contact else None,
        "bound_hits_per_frame": float(np.median([c["bound_hits"] for c in contact])) if contact else None,
        "overflows": sum(c["overflows"] for c in contact) if contact else None,
        "min_clearance_m": min((c["min_clearance"] for c in contact), default=None),
        "max_intersections_between": max(r["intersections_between"] for r in frames),
        "max_intersections_self": max(r["intersections_self"] for r in frames),
        "final_intersections": frames[-1]["intersections_between"] + frames[-1]["intersections_self"],
    })
    distances = [r["smallest_distance_m"] for r in frames if r.get("smallest_distance_m") is not None]
    run["smallest_distance_m"] = min(distances, default=None)
    return run


class FrepdRun:
    """A frepd model stepping frames of ``substeps`` steps of 1/(fps·substeps) s; ``pin_path(t)``
    (optional) gives the pinned vertices' targets (user's order, m) at time t (s)."""

    def __init__(self, model, fps: int, substeps: int, method: str, iterations: int,
                 pin_path: Callable[[float], np.ndarray] | None = None, pinned: np.ndarray | None = None):
        self.model, self.substeps, self.dt = model, substeps, 1.0 / (fps * substeps)
        self.solver = PDSolver(model, method, iterations=iterations)
        self.state, self.spare, self.control = model.state(), model.state(), model.control()
        self.pin_path, self.pinned, self.time = pin_path, pinned, 0.0
        self.targets = model.rest_positions.astype(np.float64).copy()
        self.triangles, self.bodies = model.surface_triangles, triangle_bodies(model)
        self.tuning_ms = _timed_ms(lambda: self.solver.parameters(self.dt))

    def step_frame(self) -> dict | None:
        """Advance one frame; returns its contact summary (:func:`frepd.run.frame_contact`)."""
        stats = []
        for _ in range(self.substeps):
            self.time += self.dt
            if self.pin_path is not None:
                self.targets[self.pinned] = self.pin_path(self.time)
                self.control.set_pin_targets(self.targets)
            s = self.solver.step(self.state, self.spare, self.control, self.dt)
            if s.failed:
                raise FrepdInputError(f"a step failed at t = {self.time:.4f} s: {s.reason}")
            self.state, self.spare = self.spare, self.state
            stats.append(s)
        self.state.positions()  # waits for the device
        return frame_contact(stats)

    def check(self) -> dict:
        return surface_check(self.state.positions(), self.triangles, self.bodies)


def _timed_ms(action: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    action()
    return 1e3 * (time.perf_counter() - t0)


def run_pile(count: int, contact: bool, frames: int, device: str, precision: str, method: str,
             iterations: int, substeps: int) -> dict:
    """One row of the pile: ``count`` cows, contact ``contact``, ``frames`` measured frames."""
    model = build_pile(count, contact, device, precision)
    run = FrepdRun(model, PILE_FPS, substeps, method, iterations)
    row = {"case": "pile", "solver": "frepd", "cows": count, "contact": contact, "tets": len(model.tets),
           "particles": int(model.particle_count), "surface_triangles": len(run.triangles),
           "tuning_ms": run.tuning_ms}
    row.update(time_frames(run.step_frame, run.check, frames, not model.device.is_cuda))
    return summarize(row, len(model.tets), substeps, iterations)


def run_twist(vertices: int, contact: bool, frames: int, device: str, precision: str, method: str,
              iterations: int, substeps: int, rate: float) -> dict:
    """One frepd row of the twist: the cloth of ``vertices``² vertices, self-contact ``contact``."""
    model, V, pinned = build_twist(vertices, contact, device, precision)
    run = FrepdRun(model, TWIST_FPS, substeps, method, iterations,
                   pin_path=lambda t: twisted_ends(V, pinned, t, rate), pinned=pinned)
    row = {"case": "twist", "solver": "frepd", "vertices": len(V), "contact": contact,
           "triangles": len(run.triangles), "tuning_ms": run.tuning_ms}
    row.update(time_frames(run.step_frame, run.check, frames, not model.device.is_cuda))
    return summarize(row, len(run.triangles), substeps, iterations)


def pile_scaling(rows: list[dict]) -> dict:
    """Per contact setting, the per-tet frame time of the largest pile over that of the smallest
    (1 is linear scaling), with the two cow counts."""
    out = {}
    for contact in (True, False):
        piles = sorted((r for r in rows if r["case"] == "pile" and r["contact"] is contact), key=lambda r: r["cows"])
        if len(piles) >= 2:
            out["on" if contact else "off"] = {"from_cows": piles[0]["cows"], "to_cows": piles[-1]["cows"],
                                               "per_tet_ratio": piles[-1]["us_per_element_frame"]
                                               / piles[0]["us_per_element_frame"]}
    return out


def run_contact(cases=("pile", "twist"), cows=(2, 4), frames: int = 6, twist_frames: int = 20,
                cloth_vertices: int = CLOTH_VERTICES, device: str = "cpu", precision: str = "float32",
                method: str = METHOD, iterations: int = ITERATIONS, pile_substeps: int = PILE_SUBSTEPS,
                twist_substeps: int = TWIST_SUBSTEPS, twist_rate: float = TWIST_RATE, newton: bool = True,
                progress=None) -> dict:
    """The rows of ``cases`` (pile: one per cow count in ``cows``; twist: frepd, and Newton's
    VBD when ``newton`` and importable), each with contact on and off; ``frames`` / ``twist_frames``
    measured frames after one warm-up frame. Returns the JSON document (see the module's doc)."""
    import warp as wp

    if frames < 1 or twist_frames < 1 or iterations < 1 or pile_substeps < 1 or twist_substeps < 1:
        raise FrepdInputError("--frames, --twist-frames, --iterations and the substeps must be at least 1")
    if not all(isinstance(n, int) and 1 <= n <= 64 for n in cows) or not cows:
        raise FrepdInputError(f"--cows must be cow counts from 1 to 64, got {list(cows)}")
    if not 3 <= cloth_vertices <= 200:
        raise FrepdInputError(f"--cloth-vertices must be from 3 to 200, got {cloth_vertices}")
    if not all(c in ("pile", "twist") for c in cases) or not cases:
        raise FrepdInputError(f"--cases must be pile and/or twist, got {', '.join(cases)}")
    rows = []
    for contact in (True, False):
        for n in cows if "pile" in cases else ():
            if progress:
                progress(f"pile of {n} cows, contact {'on' if contact else 'off'}")
            rows.append(run_pile(n, contact, frames, device, precision, method, iterations, pile_substeps))
        if "twist" in cases:
            if progress:
                progress(f"twist, frepd, self-contact {'on' if contact else 'off'}")
            rows.append(run_twist(cloth_vertices, contact, twist_frames, device, precision, method, iterations,
                                  twist_substeps, twist_rate))
            if newton and newton_available():
                from frepd.bench.contact_newton import run_newton_twist

                if progress:
                    progress(f"twist, Newton VBD, self-contact {'on' if contact else 'off'}")
                rows.append(run_newton_twist(cloth_vertices, contact, twist_frames, device, twist_substeps,
                                             twist_rate))
    return {"benchmark": "contact", "device": str(wp.get_device(device)), "precision": precision,
            "machine": machine_description(), **run_context(), "method": method, "iterations": iterations,
            "frames": frames, "twist_frames": twist_frames, "warmup": 1,
            "pile": {"fps": PILE_FPS, "substeps": pile_substeps, "cow_size_m": COW_SIZE,
                     "youngs_modulus": COW_MATERIAL.youngs_modulus, "poisson_ratio": COW_MATERIAL.poisson_ratio,
                     "density": COW_MATERIAL.density},
            "twist": {"fps": TWIST_FPS, "substeps": twist_substeps, "rate_rad_per_s": twist_rate,
                      "cloth_vertices": cloth_vertices, "size_m": [CLOTH_LENGTH, CLOTH_WIDTH],
                      "youngs_modulus": CLOTH_MATERIAL.youngs_modulus, "thickness": CLOTH_MATERIAL.thickness,
                      "density": CLOTH_MATERIAL.density},
            "newton": newton_version() if newton and "twist" in cases else None,
            "scaling": pile_scaling(rows), "rows": rows}


def newton_available() -> bool:
    """Whether NVIDIA Newton can be imported."""
    return newton_version() is not None


def newton_version() -> str | None:
    """Newton's version, or None when it is not installed."""
    try:
        import newton
    except ImportError:
        return None
    return newton.__version__
