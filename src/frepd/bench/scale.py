"""``frepd bench scale``: cost of one local/global iteration from ~1K tets up.

Boxes of n³ cubes (6 tets each, Kuhn subdivision, side 1 m) stretched and twisted as in the
convergence test (docs/design.md, "Convergence test"), no gravity, no contact, h = 1/30 s, float32, Chebyshev with
fixed ρ = 0.99, γ = 0.9 (the step's parameters do not change its cost). Each row is one
material (raw strain stiffness, or E/ν with a strain and a volume constraint per tet) and one
vertex order (ORDERS: the mesh as built, shuffled, or shuffled then reordered by
:func:`frepd.reorder.reorder_mesh` — the model then keeps that order — or by
``ModelBuilder.finalize``'s default Morton order, "finalize", what a user's model gets); its
time per iteration is the median (and the minimum) of ``repeats`` steps after a warm-up step,
in wall-clock time and (CPU device) in process CPU time. All rows of one mesh are measured in
interleaved rounds, so that their ratios hold on a shared machine whose load changes (absolute
wall-clock times do not).

Bytes per iteration are read from the data layout: every array each kernel of one iteration
reads or writes, counted once per launch (an ideal cache), over the copy bandwidth of a Warp
copy kernel measured in the same run on the same device: the roofline fraction.

Tuning (up to ``tune_max_tets``): the automatic ρ/γ of a Chebyshev solver with the row's
iteration count, timed cold in an empty temporary disk cache (``tuning_ms``: Lanczos bounds of
D⁻¹A on the device, then the rule the budget allows, ``tuning_rule``) and by a second solver
reading that cache (``tuning_cached_ms``).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from frepd.bench import machine_description
from frepd.bench.convergence import normalize, stretch_and_twist
from frepd.errors import FrepdInputError
from frepd.physics.builder import ModelBuilder
from frepd.physics.materials import Material
from frepd.physics.surface_contact import ContactSettings
from frepd.precision import kernel_module
from frepd.reorder import reorder_mesh
from frepd.solvers.pd import PDSolver

DT = 1.0 / 30.0
RHO, GAMMA = 0.99, 0.9
MATERIALS = {"strain": Material(stiffness=1e5), "E/nu": Material(youngs_modulus=1e5, poisson_ratio=0.3)}
ORDERS = ("as-built", "shuffled", "morton", "rcm", "finalize")
DEFAULT_MAX_TETS = 110_000
DEFAULT_TUNE_MAX_TETS = 1_000_000
COPY_ELEMENTS = 1 << 23  # 8M vec3 (96 MB in float32) per buffer: far beyond any cache


def run_context() -> dict:
    """Versions of frepd and Warp and the machine's 1-minute load average when a benchmark
    starts (on a shared machine, timings scale with it), for benchmark records."""
    import os

    import warp as wp

    import frepd

    return {"frepd": frepd.__version__, "warp": wp.config.version, "load_average": os.getloadavg()[0]}


def box_mesh(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A unit box of n³ cubes, each split into 6 positively oriented tets: ((n+1)³×3, 6n³×4)."""
    g = np.stack(np.meshgrid(*[np.linspace(-0.5, 0.5, n + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    ijk = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
    index = lambda c: (c[:, 0] * (n + 1) + c[:, 1]) * (n + 1) + c[:, 2]  # noqa: E731
    tets = []
    for p in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        corner = ijk.copy()
        path = [index(corner)]
        for axis in p:
            corner = corner.copy()
            corner[:, axis] += 1
            path.append(index(corner))
        tets.append(np.stack(path, axis=1))
    return g, np.stack(tets, axis=1).reshape(-1, 4)


def box_sizes(max_tets: int) -> list[int]:
    """Box resolutions n with 6n³ from ~1.3K tets up to ``max_tets`` (about ×3 apart)."""
    sizes = [n for n in (6, 9, 12, 18, 26, 38, 55, 80) if 6 * n**3 <= max_tets]
    if not sizes:
        raise FrepdInputError(f"--max-tets must be at least {6 * 6**3} (the smallest box), got {max_tets}")
    return sizes


def ordered(vertices: np.ndarray, tets: np.ndarray, order: str, seed: int = 0):
    """The mesh in vertex/element order ``order`` (see ORDERS); Morton and RCM start from the
    shuffled mesh, so they show what the reordering recovers from a bad input order."""
    if order not in ORDERS:
        raise FrepdInputError(f"unknown order '{order}' in --orders; choose from {', '.join(ORDERS)}")
    if order == "as-built":
        return vertices, tets
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(vertices))
    rank = np.empty_like(perm)
    rank[perm] = np.arange(len(perm))
    X, T = vertices[perm], rank[tets][rng.permutation(len(tets))]
    if order in ("shuffled", "finalize"):  # "finalize": the builder reorders the shuffled mesh
        return X, T
    X, T, _, _ = reorder_mesh(X, T, order)
    return X, T


def copy_bandwidth(device: str, precision: str, repeats: int = 5) -> float:
    """Bytes per second (read + write) of Warp's copy kernel on ``device``, median of repeats."""
    import warp as wp

    g = kernel_module("solvers.pd.kernels.combine", precision)
    vec3 = wp.vec3f if precision == "float32" else wp.vec3d
    src = wp.ones(COPY_ELEMENTS, dtype=vec3, device=device)
    dst = wp.zeros_like(src)
    times = []
    for k in range(repeats + 1):
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        wp.launch(g.copy_vec3, COPY_ELEMENTS, inputs=[src], outputs=[dst], device=device)
        wp.synchronize_device(device)
        if k:
            times.append(time.perf_counter() - t0)
    return 2 * src.capacity / float(np.median(times))


def bytes_per_iteration(model, fused: bool = False, check_every: int = 1) -> int:
    """Bytes one Chebyshev iteration moves (no contact, no pins): the arrays each kernel reads
    or writes, once per launch. ``fused``: strain and volume share one kernel (one read of q,
    the tets and Dm⁻¹); the convergence check (energy and residual sums, best iterate) runs
    every ``check_every`` iterations."""
    s = np.dtype(model.precision).itemsize
    n, vec3 = model.particle_count, 3 * s
    total = 0
    tet_groups = [g for g in model.groups if g.kind in ("strain", "volume")]
    for g in model.groups:
        per = {"strain": 16 + 9 * s, "volume": 16 + 9 * s, "membrane": 12 + 4 * s, "bending": 16 + 5 * s,
               "attachment": 4 + vec3}[g.kind]
        shared = fused and g.kind == "volume" and len(tet_groups) == 2
        per = per - (16 + 9 * s) if shared else per
        nv = g.vertices.shape[1]
        # weights, limits (tets, triangles), slot writes, energy write, plus the step's start and
        # the iterate (the move from it) read per launch
        per += s + (2 * s if g.kind in ("strain", "volume", "membrane") else 0) + nv * vec3 + s
        total += g.count * per + (0 if shared else 2 * n * vec3)
    slots = model.slot_count
    # residual: q, s, mass, pinned, contact state, incidence offsets + the slots' forces, diagonal;
    # writes Jacobi increment, vertex energy, squared residual (no CSR: the slots hold forces)
    total += n * (2 * vec3 + s + 4 + 4 + 4 + s + vec3 + 2 * s) + slots * (4 + vec3)
    # convergence check: energy and residual sums, best iterate (read q, write best)
    total += (model.constraint_count * s + 2 * n * s + 2 * n * vec3) / check_every
    total += 4 * n * vec3  # Chebyshev combine: three reads, one write
    return int(total)


class LocalKernels:
    """The strain + volume projections of a model at one iterate, launched as two project_tets
    (``separate``) or as one project_strain_volume (``fused``)."""

    def __init__(self, model, q):
        import warp as wp

        self.model, self.q, self.moves = model, q, wp.zeros_like(q)
        self.c = kernel_module("constraints", model.precision)
        self.strain, self.volume = model.group("strain"), model.group("volume")
        self.slots = wp.zeros(model.slot_count, dtype=model.types.Vec3, device=model.device)
        self.energy = wp.zeros(model.constraint_count, dtype=model.types.Real, device=model.device)
        self.index = wp.array(self.c.volume_index_of(self.strain.vertices, self.volume.vertices), dtype=wp.int32,
                              device=model.device)

    def separate(self) -> None:
        """Launch the strain and the volume projections as two project_tets kernels (into ``slots`` and
        ``energy``)."""
        import warp as wp

        m, c = self.model, self.c
        for k, g in enumerate((self.strain, self.volume)):
            d = m.device_groups[g.kind]
            wp.launch(c.project_tets, g.count, device=m.device, outputs=[self.slots, self.energy],
                      inputs=[self.q, self.moves, d["tets"], d["dm_inv"], d["weights"], d["limits"],
                              (c.STRAIN, c.VOLUME)[k], k * self.strain.count, m.slot_offsets[g.kind]])

    def fused(self) -> None:
        """Launch the strain and volume projections as one project_strain_volume kernel (into ``slots`` and
        ``energy``)."""
        import warp as wp

        m, s, v = self.model, self.model.device_groups["strain"], self.model.device_groups["volume"]
        wp.launch(self.c.project_strain_volume, self.strain.count, device=m.device, outputs=[self.slots, self.energy],
                  inputs=[self.q, self.moves, s["tets"], s["dm_inv"], s["weights"], s["limits"], self.index,
                          v["weights"], v["limits"], 0, m.slot_offsets["strain"], self.strain.count,
                          m.slot_offsets["volume"]])


def timed(action, device) -> tuple[float, float]:
    """(wall-clock ms, process CPU ms) of ``action`` with the device synchronised. On a CPU
    device the CPU time leaves out the time the process waited for a core: on a shared,
    oversubscribed machine it estimates what an idle core would take."""
    import warp as wp

    wp.synchronize_device(device)
    t0, c0 = time.perf_counter(), time.process_time()
    action()
    wp.synchronize_device(device)
    return 1e3 * (time.perf_counter() - t0), 1e3 * (time.process_time() - c0)


def timed_tuning(model, iterations: int) -> dict:
    """Automatic ρ/γ of a Chebyshev solver of ``iterations`` iterations on ``model``, timed cold
    (an empty disk cache: spectrum, rule, probes where they pay) and again by a second solver
    (read from the disk cache), in a temporary cache folder that is removed afterwards."""
    import os
    import tempfile

    def tuned():
        t0 = time.perf_counter()
        tuning = PDSolver(model, "chebyshev", iterations=iterations).tuning(DT)
        return tuning, 1e3 * (time.perf_counter() - t0)

    saved = os.environ.get("FREPD_CACHE_DIR")
    with tempfile.TemporaryDirectory(prefix="frepd-bench-cache-") as folder:
        os.environ["FREPD_CACHE_DIR"] = folder
        try:
            (cold, cold_ms), (warm, warm_ms) = tuned(), tuned()
        finally:
            if saved is None:
                del os.environ["FREPD_CACHE_DIR"]
            else:
                os.environ["FREPD_CACHE_DIR"] = saved
    return {"tuning_ms": cold_ms, "tuning_cached_ms": warm_ms, "tuning_cache_hit": warm.cached,
            "tuning_rule": cold.rule, "tuning_rho": cold.rho, "tuning_gamma": cold.gamma, "spectrum": cold.spectrum}


class Variant:
    """One (mesh order, material) case of a mesh: its model, solver, start state and timings."""

    def __init__(self, vertices, tets, material: str, device: str, precision: str, iterations: int, tune: bool,
                 vertex_order: str = "none"):
        t0 = time.perf_counter()
        rest = normalize(vertices)
        builder = ModelBuilder(gravity=(0.0, 0.0, 0.0))
        builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
        builder.add_solid(rest, tets, MATERIALS[material])
        self.model = builder.finalize(device=device, precision=precision, vertex_order=vertex_order)
        self.build_ms = 1e3 * (time.perf_counter() - t0)
        self.material, self.iterations = material, iterations
        self.tuning = timed_tuning(self.model, iterations) if tune else None
        self.solver = PDSolver(self.model, "chebyshev", iterations=iterations, rho=RHO, gamma=GAMMA)
        self.start, self.out = self.model.state(stretch_and_twist(rest)), self.model.state()
        self.local = LocalKernels(self.model, self.start.q) if self.model.group("volume") is not None else None
        t0 = time.perf_counter()
        self.step()
        # the local/global split is timed in eager launches; the timed steps replay a graph
        self.solver.use_graph = False
        self.split = self.step()
        self.solver.use_graph = True
        self.step()  # the first graph step of these states captures (the first one ran eagerly)
        if self.local is not None:
            self.local.separate()
            self.local.fused()
        self.warmup_ms = 1e3 * (time.perf_counter() - t0)
        self.runs, self.cpu_ms, self.separate_ms, self.fused_ms = [], [], [], []

    def step(self):
        """One PD step of DT s from ``start`` into ``out``; returns the solver's StepStats."""
        return self.solver.step(self.start, self.out, None, DT)

    def measure_once(self) -> None:
        """One timed step, and one timed launch of each local-kernel variant."""
        runs = []
        _, cpu_ms = timed(lambda: runs.append(self.step()), self.model.device)
        self.runs.append(runs[0])
        self.cpu_ms.append(cpu_ms)
        if self.local is not None:
            self.separate_ms.append(timed(self.local.separate, self.model.device))
            self.fused_ms.append(timed(self.local.fused, self.model.device))

    def row(self, copy_bandwidth_gbps: float) -> dict:
        """The result row of this case: sizes; ms and ns per (tet-)iteration of the median and the fastest step;
        process CPU ms (CPU devices only); the local/global split; build, warm-up and tuning ms; bytes per
        iteration, GB/s and the fraction of ``copy_bandwidth_gbps`` (GB/s) they reach; with a volume group, the
        separate and fused local-kernel ms."""
        m, k = self.model, self.iterations
        median = self.runs[int(np.argsort([r.total_ms for r in self.runs])[len(self.runs) // 2])]
        ms = median.total_ms / k
        fastest = min(r.total_ms for r in self.runs) / k
        check_every = getattr(self.solver, "check_every", 1)  # the solver's check interval, where it has one
        nbytes = bytes_per_iteration(m, check_every=check_every)
        split = self.split
        local = None if split.local_ms is None else split.local_ms / (split.local_ms + split.global_ms)
        cpu = None if m.device.is_cuda else float(np.median(self.cpu_ms)) / k  # host CPU time means nothing on a GPU
        row = {
            "material": self.material, "vertices": int(m.particle_count), "tets": int(len(m.tets)),
            "constraints": int(m.constraint_count), "ms_per_iteration": ms, "min_ms_per_iteration": fastest,
            "ns_per_tet_iteration": 1e6 * ms / len(m.tets), "min_ns_per_tet_iteration": 1e6 * fastest / len(m.tets),
            "cpu_ms_per_iteration": cpu, "cpu_ns_per_tet_iteration": None if cpu is None else 1e6 * cpu / len(m.tets),
            "local_ms_per_iteration": None if split.local_ms is None else split.local_ms / k,
            "global_ms_per_iteration": None if split.global_ms is None else split.global_ms / k,
            "local_fraction": local,
            "build_ms": self.build_ms, "warmup_ms": self.warmup_ms,
            **(self.tuning or {"tuning_ms": None}),
            "bytes_per_iteration": nbytes, "check_every": check_every, "GB_per_s": nbytes / ms * 1e-6,
            "roofline_fraction": nbytes / ms * 1e-6 / copy_bandwidth_gbps,
        }
        if self.local is not None:
            (separate, separate_cpu), (fused, fused_cpu) = (np.median(self.separate_ms, axis=0),
                                                            np.median(self.fused_ms, axis=0))
            row["local_kernels"] = {"separate_ms": float(separate), "fused_ms": float(fused),
                                    "speedup": float(separate / fused), "separate_cpu_ms": float(separate_cpu),
                                    "fused_cpu_ms": float(fused_cpu), "cpu_speedup": float(separate_cpu / fused_cpu)}
            row["bytes_per_iteration_fused"] = bytes_per_iteration(m, fused=True, check_every=check_every)
        return row


def run_scale(device: str = "cpu", precision: str = "float32", max_tets: int = DEFAULT_MAX_TETS,
              materials=("strain", "E/nu"), orders=("as-built",), mesh: str | Path | None = None,
              iterations: int = 32, repeats: int = 5, tune_max_tets: int = DEFAULT_TUNE_MAX_TETS,
              time_limit: float = 600.0, progress=None) -> dict:
    """Rows for every box size up to ``max_tets`` (and ``mesh``, if given) × material × order.

    Larger boxes are skipped once ``time_limit`` seconds have passed (``skipped`` lists them);
    the automatic ρ/γ is timed only up to ``tune_max_tets`` tets. Returns the JSON document."""
    import warp as wp

    for m in materials:
        if m not in MATERIALS:
            raise FrepdInputError(f"unknown material '{m}' in --materials; choose from {', '.join(MATERIALS)}")
    for o in orders:
        if o not in ORDERS:
            raise FrepdInputError(f"unknown order '{o}' in --orders; choose from {', '.join(ORDERS)}")
    if iterations < 1 or repeats < 1:
        raise FrepdInputError("--iterations and --repeats must be at least 1")
    meshes = [(f"box n={n}", *box_mesh(n)) for n in box_sizes(max_tets)]
    if mesh is not None:
        from frepd.io.meshes import load_solid

        meshes.append((Path(mesh).name, *load_solid(mesh)))
    started = time.perf_counter()
    result = {"benchmark": "scale", "device": str(wp.get_device(device)), "precision": precision,
              "machine": machine_description(), **run_context(), "dt": DT, "rho": RHO, "gamma": GAMMA,
              "iterations": iterations, "repeats": repeats, "tune_max_tets": tune_max_tets,
              "time_limit_s": time_limit, "rows": [], "skipped": []}
    if progress:
        progress("copy bandwidth")
    result["copy_bandwidth_GB_per_s"] = copy_bandwidth(device, precision) * 1e-9
    for name, vertices, tets in meshes:
        if time.perf_counter() - started > time_limit:
            result["skipped"].append(name)
            continue
        variants = {}
        for order in orders:
            X, T = ordered(vertices, tets, order)
            for material in materials:
                if progress:
                    progress(f"{name}, {order}, {material}: build and warm up")
                variants[order, material] = Variant(X, T, material, device, precision, iterations,
                                                    len(T) <= tune_max_tets,
                                                    "morton" if order == "finalize" else "none")
        for r in range(repeats):  # rounds over all variants: each sees the same machine load
            if progress:
                progress(f"{name}: round {r + 1} of {repeats}")
            for variant in variants.values():
                variant.measure_once()
        for (order, _), variant in variants.items():
            result["rows"].append({"mesh": name, "order": order, **variant.row(result["copy_bandwidth_GB_per_s"])})
        del variants  # free this size's models before the next
    result["seconds"] = time.perf_counter() - started
    return result


def plot_scale(result: dict, path: str | Path) -> None:
    """ns per tet-iteration (process CPU time on a CPU device) against tets, one line per
    material and order (log x)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    series: dict = {}
    for row in result["rows"]:
        if row["mesh"].startswith("box"):
            series.setdefault((row["material"], row["order"]), []).append(row)
    cpu = all(r["cpu_ns_per_tet_iteration"] is not None for r in result["rows"])
    key = "cpu_ns_per_tet_iteration" if cpu else "ns_per_tet_iteration"
    for (material, order), rows in sorted(series.items()):
        ax.semilogx([r["tets"] for r in rows], [r[key] for r in rows], "o-", label=f"{material}, {order}")
    ax.set_xlabel("tetrahedra")
    ax.set_ylabel("ns per tet-iteration" + (" (process CPU time)" if cpu else ""))
    ax.set_ylim(bottom=0)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"one Chebyshev iteration, {result['device']}, {result['precision']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
