"""The extreme-parameter grid at small size: a 162-tet box and a 128-triangle shell,
E = 1e3 … 1e9 Pa, dt = 1/600 … 1/10 s, dropped, inverted, crushed and pulled-apart starts, with
the Chebyshev and the direct global step. One row per case: finite or not, failed steps, energy
bounded, inverted elements and height ratio at the end. tests/test_extreme.py builds its cases
from the same models."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from importlib import resources

import numpy as np

from frepd.physics.surface_contact import ContactSettings

SIZE = 0.3  # m: the box's edge
SHELL_WIDTH = 0.5  # m: the square shell's edge
STARTS = ("drop", "inverted", "crushed", "pulled")
BODIES = ("box", "shell")
METHODS = ("chebyshev", "direct")
YOUNGS_MODULI = (1e3, 1e6, 1e9)  # Pa: the default (coarse) grid
TIME_STEPS = (1 / 600, 1 / 60, 1 / 10)  # s
FULL_YOUNGS_MODULI = (1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9)
FULL_TIME_STEPS = (1 / 600, 1 / 240, 1 / 60, 1 / 30, 1 / 10)
DURATION_S = 0.6  # simulated time per case: a 5 cm drop lands and, when stiff, rests
ENERGY_TOLERANCE = 1e-3  # of M·|g|·SIZE, on top of what the start stores
# time step (s) of the one evaluation that measures the elastic energy a start holds: short enough
# that gravity moves nothing (h²g ~ 1e-11 m)
PROBE_DT = 1e-6
ROW_KEYS = ("E_pa", "dt_s", "body", "start", "method", "precision", "steps", "finite", "first_non_finite_step",
            "failed_steps",
            "unconverged_steps",
            "energy_bounded", "energy_rise_j", "inverted_tets", "height_ratio")  # what :func:`measure` returns


@dataclass
class Case:
    """One body and start: the finalized ``model``, rest positions ``rest`` (N×3, m), its
    elements (``tets`` M×4 or ``triangles`` M×3), the start ``q`` (N×3, m) and the ``control``
    (pin targets)."""

    body: str
    start: str
    youngs_modulus: float
    model: object
    rest: np.ndarray
    elements: np.ndarray
    q: np.ndarray
    control: object

    @cached_property
    def stored_energy_j(self) -> float:
        """The elastic energy (J) the start holds with its pins at their targets, which the motion
        may release: PD's potential ½ Σ w ‖A q - P(A q)‖² over every constraint group (strain,
        volume, membrane, bending), evaluated by frepd's own projections at the start."""
        import frepd

        solver = frepd.PDSolver(self.model, "jacobi", iterations=1, rho=0.0, gamma=1.0, history=True)
        stats = solver.step(self.model.state(self.q), self.model.state(), self.control, PROBE_DT)
        return float(stats.energy[0])


def tet_volumes(q: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Six times the signed volume (m³) of every tetrahedron of ``tets`` at positions ``q``."""
    a, b, c, d = (q[tets[:, k]] for k in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a)


def volume_ratios(rest: np.ndarray, tets: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Volume of every tetrahedron at ``q`` over its rest volume (negative: inside out)."""
    return tet_volumes(q, tets) / tet_volumes(rest, tets)


def box(youngs_modulus: float, start: str = "drop", device: str = "cpu", precision: str = "float32") -> Case:
    """A SIZE-m box of 3³ cubes (162 tets, ν = 0.3, 1000 kg/m³) 5 cm above a ground with friction
    0.5. ``start``: "drop" (at rest), "inverted" (mirrored in x, every tet inside out), "crushed"
    (flattened to 1 % of its height) or "pulled" (the vertices of its two x faces pinned and
    pulled to three times their distance)."""
    import frepd
    from frepd.scene.objects import box_grid

    rest, tets = box_grid((3, 3, 3), (SIZE, SIZE, SIZE))
    rest = rest + [0.0, SIZE / 2 + 0.05, 0.0]
    builder = frepd.ModelBuilder()
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest, tets, frepd.Material(youngs_modulus=youngs_modulus, poisson_ratio=0.3, density=1000))
    builder.add_ground(0.0, friction=0.5)
    pins = np.flatnonzero(np.abs(rest[:, 0]) > SIZE / 2 - 1e-6) if start == "pulled" else np.zeros(0, int)
    builder.pin(pins)
    model = builder.finalize(device, precision)
    q = rest.copy()
    if start == "inverted":
        q[:, 0] = -rest[:, 0]
    elif start == "crushed":
        q[:, 1] = 0.05 + 0.01 * (rest[:, 1] - rest[:, 1].min())
    control = model.control()
    if start == "pulled":
        targets = model.rest_positions.copy()
        targets[pins, 0] *= 3.0
        control.set_pin_targets(targets)
    return Case("box", start, youngs_modulus, model, rest, tets, q, control)


def shell(youngs_modulus: float, start: str = "drop", device: str = "cpu", precision: str = "float32") -> Case:
    """A SHELL_WIDTH-m square sheet of 8×8×2 triangles (2 mm thick, 300 kg/m³) 0.3 m above the
    ground. ``start``: "drop" (flat, falls), "inverted" (mirrored in x: every normal flipped),
    "crushed" (shrunk to 1 % of its width in its plane) or "pulled" (two corners pinned, one
    moved 1 m away: three times their distance)."""
    import frepd

    n = 8
    xs = np.linspace(0.0, SHELL_WIDTH, n + 1)
    rest = np.array([[x, 0.3, z] for z in xs for x in xs])
    index = np.arange(len(rest)).reshape(n + 1, n + 1)  # [z, x]
    a, b, c, d = index[:-1, :-1], index[:-1, 1:], index[1:, 1:], index[1:, :-1]
    triangles = np.stack([np.stack([a, b, c], -1), np.stack([a, c, d], -1)], 2).reshape(-1, 3)
    builder = frepd.ModelBuilder()
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_shell(rest, triangles, frepd.Material(youngs_modulus=youngs_modulus, thickness=0.002, density=300))
    corners = [int(index[0, 0]), int(index[0, n])]
    builder.pin(corners if start == "pulled" else [])
    builder.add_ground(0.0)
    model = builder.finalize(device, precision)
    q = rest.copy()
    centre = rest.mean(axis=0)
    if start == "inverted":
        q[:, 0] = 2 * centre[0] - rest[:, 0]
    elif start == "crushed":
        q[:, [0, 2]] = centre[[0, 2]] + 0.01 * (rest[:, [0, 2]] - centre[[0, 2]])
    control = model.control()
    if start == "pulled":
        targets = model.rest_positions.copy()
        targets[corners[1], 0] += 2 * SHELL_WIDTH
        control.set_pin_targets(targets)
    return Case("shell", start, youngs_modulus, model, rest, triangles, q, control)


def spot(youngs_modulus: float, start: str = "drop", device: str = "cpu", precision: str = "float32") -> Case:
    """The bundled spot tet mesh (9621 tets) scaled to 1 m across, ν = 0.3, 1000 kg/m³, dropped
    from 5 cm above a ground with friction 0.5: a stiff, large-step case (1 GPa, h = 0.1 s) for the
    Chebyshev step's height ratio. Only the "drop" start."""
    import frepd
    from frepd.io.meshes import load_tet_mesh

    if start != "drop":
        raise ValueError(f"the spot case has only the 'drop' start, not {start!r}")
    rest, tets = load_tet_mesh(resources.files("frepd") / "data" / "spot_tets.vtk")
    rest = (rest - rest.min(axis=0)) / np.ptp(rest, axis=0).max()
    rest[:, 1] += 0.05
    builder = frepd.ModelBuilder()
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest, tets, frepd.Material(youngs_modulus=youngs_modulus, poisson_ratio=0.3, density=1000))
    builder.add_ground(0.0, friction=0.5)
    model = builder.finalize(device, precision)
    return Case("spot", start, youngs_modulus, model, rest, tets, rest.copy(), model.control())


BUILDERS = {"box": box, "shell": shell, "spot": spot}
SOLIDS = ("box", "spot")


def mechanical_energy(model, state) -> float:
    """Kinetic plus gravitational energy (J) of the free particles of ``state`` (the potential is
    zero at the origin). Pinned particles are kinematic: their motion is the input (pins pulled to
    their targets in one step move at hundreds of m/s in that step), not energy of the body."""
    free = ~model.pinned_mask
    q, v, masses = state.positions()[free], state.velocities()[free], model.masses[free]
    return float(0.5 * (masses[:, None] * v * v).sum() - (masses * (q @ model.gravity)).sum())


@dataclass
class Run:
    """What :func:`simulate` saw: the last ``state``, the mechanical ``energies`` (J) from the start
    on, every step's ``stats``, and ``first_non_finite`` (the 1-based step whose state held a NaN
    or inf, where it stopped; None when every state was finite)."""

    state: object
    energies: np.ndarray
    stats: list
    first_non_finite: int | None


def simulate(case: Case, method: str, dt: float, steps: int, iterations: int = 64) -> Run:
    """``steps`` PD steps of ``dt`` s with ``method`` ("chebyshev" or "direct") and ``iterations``
    from the case's start; stops at the first non-finite state."""
    import frepd

    solver = frepd.PDSolver(case.model, method, iterations=iterations)
    a, b = case.model.state(case.q), case.model.state()
    energies, all_stats, first_bad = [mechanical_energy(case.model, a)], [], None
    for step in range(1, steps + 1):
        all_stats.append(solver.step(a, b, case.control, dt))
        a, b = b, a
        if not (np.isfinite(a.q.numpy()).all() and np.isfinite(a.v.numpy()).all()):
            first_bad = step
            break
        energies.append(mechanical_energy(case.model, a))
    return Run(a, np.asarray(energies), all_stats, first_bad)


def energy_bounded(case: Case, energies: np.ndarray) -> bool:
    """The mechanical energy never rose above its start by more than the elastic energy the
    start stores (:attr:`Case.stored_energy_j`) plus ENERGY_TOLERANCE of M·|g|·SIZE."""
    weight = float(case.model.masses.sum()) * float(np.linalg.norm(case.model.gravity))
    return bool(energies.max() <= energies[0] + case.stored_energy_j + ENERGY_TOLERANCE * weight * SIZE)


def measure(case: Case, method: str, dt: float, duration_s: float = DURATION_S, iterations: int = 64) -> dict:
    """One grid row: simulate ``duration_s`` s (rounded to whole steps of ``dt``) and report E (Pa),
    dt (s), body, start, method, steps, finite, failed steps, energy bounded, the largest rise of
    the mechanical energy above the start (J), inverted elements at the end (tets whose volume
    has the opposite sign to their rest volume; None for shells) and the height ratio at the end
    (the box's extent along gravity over SIZE; None for shells)."""
    steps = max(1, round(duration_s / dt))
    run = simulate(case, method, dt, steps, iterations)
    finite = run.first_non_finite is None
    q = run.state.positions() if finite else None
    inverted = height = None
    if finite and case.body in SOLIDS:
        inverted = int(np.sum(volume_ratios(case.rest, case.elements, q) <= 0))
        height = float(np.ptp(q[:, 1]) / np.ptp(case.rest[:, 1]))
    return {"E_pa": case.youngs_modulus, "dt_s": dt, "body": case.body, "start": case.start, "method": method,
            "precision": case.model.precision,
            "steps": steps, "finite": finite, "first_non_finite_step": run.first_non_finite,
            "failed_steps": sum(bool(s.failed) for s in run.stats),
            "unconverged_steps": sum(not s.converged for s in run.stats),
            "energy_bounded": finite and energy_bounded(case, run.energies),
            "energy_rise_j": float(run.energies.max() - run.energies[0]),
            "inverted_tets": inverted, "height_ratio": height}


def grid(full: bool = False, device: str = "cpu", progress: Callable[[int, int], None] | None = None) -> list[dict]:
    """Every case of the grid (bodies × starts × E × dt × methods) measured with :func:`measure`;
    ``full`` takes E every decade and five time steps instead of the coarse 3 × 3; all four starts
    run on the box and the shell, the dropped spot on top, and the stiffest dropped shell again in
    float64 (:func:`float64_rows`). ``progress(done, total)`` is called after each case."""
    moduli, steps = (FULL_YOUNGS_MODULI, FULL_TIME_STEPS) if full else (YOUNGS_MODULI, TIME_STEPS)
    cases = list(itertools.product(BODIES, STARTS, moduli)) + [("spot", "drop", e) for e in moduli]
    rows, total = [], len(cases) * len(steps) * len(METHODS) + len(METHODS)
    for body, start, youngs_modulus in cases:
        case = BUILDERS[body](youngs_modulus, start, device)
        for dt, method in itertools.product(steps, METHODS):
            rows.append(measure(case, method, dt))
            if progress is not None:
                progress(len(rows), total)
    rows += float64_rows(moduli, steps)
    return rows


def float64_rows(moduli=YOUNGS_MODULI, steps=TIME_STEPS) -> list[dict]:
    """The stiffest dropped shell at the smallest dt again in float64: in float32 the rounding
    of its membrane forces exceeds its weight (a 2 mm sheet at 1 GPa), which float64 resolves."""
    case = shell(max(moduli), "drop", precision="float64")
    return [measure(case, method, min(steps)) for method in METHODS]


def summary(rows: list[dict]) -> dict:
    """Counts over grid rows: cases, finite, energy bounded, with failed steps, and the lowest and
    highest height ratio of the stiffest dropped box and spot (E = max) with each method."""
    stiff = max(r["E_pa"] for r in rows)

    def ratios(body: str) -> dict:
        return {m: [r["height_ratio"] for r in rows if r["E_pa"] == stiff and r["body"] == body
                    and r["start"] == "drop" and r["method"] == m and r["height_ratio"] is not None] for m in METHODS}

    return {"cases": len(rows), "finite": sum(r["finite"] for r in rows),
            "energy_bounded": sum(r["energy_bounded"] for r in rows),
            "with_failed_steps": sum(r["failed_steps"] > 0 for r in rows),
            "stiff_drop_height_ratio": {body: {m: [min(v), max(v)] if v else None for m, v in ratios(body).items()}
                                        for body in SOLIDS},
            "duration_s": DURATION_S, "stiffest_pa": stiff}
