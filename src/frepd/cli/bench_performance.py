"""``frepd bench frames | scale | peers``: the performance benchmarks of issue 9."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.markup import escape
from rich.table import Table

from frepd.cli.app import (
    JSON_HELP,
    bench_app,
    check_json_output,
    console,
    guard,
    resolve_device,
    write_json_output,
    wrote,
)
from frepd.errors import FrepdInputError


def _names(text: str, option: str) -> list[str]:
    names = [s.strip() for s in text.split(",") if s.strip()]
    if not names:
        raise FrepdInputError(f"{option} needs at least one comma-separated name")
    return names


def _check_outputs(json_path: Path | None, plot: Path | None) -> None:
    from frepd.io.atomic import check_output_path

    check_json_output(json_path)
    if plot is not None:
        check_output_path(plot, (".png",), option="--plot")


def _ms(value: float | None, digits: int = 2) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


@bench_app.command("frames")
def bench_frames(
    tests: str = typer.Option("1,2,3", help="Comma-separated paper tests (1, 2, 3)."),
    frames: int = typer.Option(10, help="Measured frames per test (medians reported)."),
    warmup: int = typer.Option(4, help="Frames run before measuring (the first one compiles; the two states "
                                       "each run eagerly once, then capture their graph)."),
    device: str = typer.Option("cpu", help="cpu, cuda or auto."),
    precision: str = typer.Option("float32", help="float32 or float64."),
    json_path: Path | None = typer.Option(None, "--json", help=JSON_HELP),
) -> None:
    """The paper's per-frame table for its tests 1–3: simulation, tessellation (L = 8), exact render (640×480)."""
    from frepd.bench.frames import run_frames

    def action():
        _check_outputs(json_path, None)
        try:
            chosen = [int(t) for t in _names(tests, "--tests")]
        except ValueError:
            raise FrepdInputError(f"--tests must be comma-separated numbers among 1, 2, 3, got {tests!r}") from None
        dev = resolve_device(device)
        with console.status("benchmarking") as status:
            result = run_frames(chosen, dev, precision, frames, warmup, progress=status.update)
        write_json_output(json_path, result)
        table = Table(title=f"paper tests, {result['device']}, {result['precision']}, {result['iterations']} "
                            f"iterations, h = 1/60 s; medians of {frames} frames after {warmup}")
        for col in ("test", "patches", "perturbations", "particles", "constraints", "sim ms", "tess ms",
                    "render ms", "total ms", "FPS", "sim CPU ms", "total CPU ms", "tuning ms", "first frame ms"):
            table.add_column(col, justify="right")
        for r in result["rows"]:
            table.add_row(str(r["test"]), str(r["patches"]), str(r["perturbations"]), str(r["particles"]),
                          str(r["constraints"]), _ms(r["simulation_ms"]), _ms(r["tessellation_ms"]),
                          _ms(r["render_ms"]), _ms(r["total_ms"]), f"{r['fps']:.1f}", _ms(r["simulation_cpu_ms"]),
                          _ms(r["total_cpu_ms"]), _ms(r["tuning_ms"], 0), _ms(r["first_frame_ms"], 0))
        console.print(table)
        console.print(f"frepd {result['frepd']}, Warp {result['warp']}")
        wrote(json_path)

    guard(action)


@bench_app.command("scale")
def bench_scale(
    max_tets: int = typer.Option(110_000, help="Largest box (tets); 1000000 for the 1M-tet box."),
    materials: str = typer.Option("strain,E/nu", help="strain (raw stiffness) and/or E/nu (strain + volume)."),
    orders: str = typer.Option("as-built", help="Vertex orders: as-built, shuffled, morton, rcm, finalize "
                                                "(comma-separated)."),
    mesh: Path | None = typer.Option(None, help="Also measure this tet mesh or closed surface."),
    iterations: int = typer.Option(32, help="Iterations of each timed step."),
    repeats: int = typer.Option(5, help="Timed rounds, one step of every row each (median and minimum reported)."),
    tune_max_tets: int = typer.Option(1_000_000, help="Time the automatic ρ/γ up to this many tets."),
    time_limit: float = typer.Option(600.0, help="Seconds after which larger boxes are skipped."),
    device: str = typer.Option("cpu", help="cpu, cuda or auto."),
    precision: str = typer.Option("float32", help="float32 or float64."),
    json_path: Path | None = typer.Option(None, "--json", help=JSON_HELP),
    plot: Path | None = typer.Option(None, help="Where to write a PNG of ns per tet-iteration."),
) -> None:
    """Time per local/global iteration on tet boxes from ~1K tets up, against the copy bandwidth."""
    from frepd.bench.scale import plot_scale, run_scale

    def action():
        _check_outputs(json_path, plot)
        dev = resolve_device(device)
        with console.status("benchmarking") as status:
            result = run_scale(dev, precision, max_tets, _names(materials, "--materials"), _names(orders, "--orders"),
                               mesh, iterations, repeats, tune_max_tets, time_limit, progress=status.update)
        write_json_output(json_path, result)
        if plot is not None:
            plot_scale(result, plot)
        table = Table(title=f"one Chebyshev iteration, {result['device']}, {result['precision']}; copy kernel "
                            f"{result['copy_bandwidth_GB_per_s']:.1f} GB/s")
        for col in ("mesh", "order", "material", "tets", "ms/it", "ns/tet-it", "CPU ns/tet-it", "local %",
                    "tuning ms", "MB/it", "GB/s", "roofline", "fused local ×"):
            table.add_column(col, justify="right")
        for r in result["rows"]:
            fused = r.get("local_kernels")
            table.add_row(escape(r["mesh"]), r["order"], escape(r["material"]), str(r["tets"]),
                          f"{r['ms_per_iteration']:.3f}", f"{r['ns_per_tet_iteration']:.0f}",
                          _ms(r["cpu_ns_per_tet_iteration"], 0),
                          "—" if r["local_fraction"] is None else f"{100 * r['local_fraction']:.0f}",
                          _ms(r["tuning_ms"], 0), f"{r['bytes_per_iteration'] / 1e6:.2f}", f"{r['GB_per_s']:.2f}",
                          f"{r['roofline_fraction']:.3f}", "—" if fused is None else f"{fused['speedup']:.2f}")
        console.print(table)
        if result["skipped"]:
            console.print(f"skipped after {time_limit:g} s: {', '.join(result['skipped'])}")
        wrote(json_path, plot)

    guard(action)


@bench_app.command("peers")
def bench_peers(
    mesh: Path = typer.Option(..., help="Tet mesh or closed surface of the stretched-and-twisted case."),
    solvers: str = typer.Option("frepd:direct,frepd:chebyshev,frepd:direct+anderson,frepd:chebyshev+anderson,"
                                "newton:vbd,newton:xpbd",
                                help="Comma-separated: frepd:direct, frepd:chebyshev, newton:vbd, newton:xpbd; "
                                     "frepd:<method>+anderson with Anderson acceleration."),
    anderson: int = typer.Option(5, help="Window m of the frepd:<method>+anderson solvers."),
    iterations: int = typer.Option(256, help="Largest iteration count of the convergence curves."),
    reference_factor: int = typer.Option(4, help="Each converged result runs this many times --iterations."),
    youngs_modulus: float = typer.Option(1e5, help="Young's modulus E (Pa)."),
    poisson_ratio: float = typer.Option(0.3, help="Poisson ratio ν."),
    device: str = typer.Option("cpu", help="cpu, cuda or auto."),
    precision: str = typer.Option("float32", help="float32 or float64 (frepd solvers)."),
    json_path: Path | None = typer.Option(None, "--json", help=JSON_HELP),
    plot: Path | None = typer.Option(None, help="Where to write a PNG of the position errors."),
) -> None:
    """One stretched-and-twisted step (the standard test, E/ν) by frepd (with and without Anderson acceleration) and
    by NVIDIA Newton's VBD and XPBD."""
    from frepd.bench.peers import plot_peers, run_peers

    def action():
        _check_outputs(json_path, plot)
        if not (youngs_modulus > 0 and -1.0 < poisson_ratio < 0.5):
            raise FrepdInputError("--youngs-modulus must be positive and --poisson-ratio in (-1, 0.5)")
        dev = resolve_device(device)
        with console.status("benchmarking") as status:
            result = run_peers(mesh, _names(solvers, "--solvers"), iterations, youngs_modulus, poisson_ratio, dev,
                               precision, reference_factor, progress=status.update, anderson=anderson)
        write_json_output(json_path, result)
        if plot is not None:
            plot_peers(result, plot)
        table = Table(title=f"{escape(mesh.name)}: {result['tets']} tets, E = {youngs_modulus:g} Pa, "
                            f"ν = {poisson_ratio}, h = 1/30 s, {result['device']}")
        for col in ("solver", "ms/it", "CPU ms/it", "it→1e-2", "it→1e-3", "ms→1e-2", "ms→1e-3"):
            table.add_column(col, justify="right")
        for name, r in result["solvers"].items():
            its, ms = r["iterations_to"], r["ms_to"]
            table.add_row(escape(name), f"{r['ms_per_iteration']:.3f}", _ms(r["cpu_ms_per_iteration"], 3),
                          *[f"> {iterations}" if its[t] is None else str(its[t]) for t in ("1e-2", "1e-3")],
                          *[_ms(ms[t], 0) for t in ("1e-2", "1e-3")])
        console.print(table)
        wrote(json_path, plot)

    guard(action)
