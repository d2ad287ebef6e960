"""``frepd bench frames | scale | peers``: the performance benchmarks."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.markup import escape
from rich.table import Table

from frepd.cli.app import (
    JSON_HELP,
    bench_app,
    bench_table,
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


def frames_tables(result: dict) -> tuple[Table, Table]:
    """The sizes and the per-frame times of ``bench frames``'s result, each under 100 columns."""
    sizes = bench_table("The paper's tests 1–3.", ("test", "patches", "perturbations", "particles", "constraints"))
    times = bench_table(f"Time per frame on {result['device']}, {result['precision']}, {result['iterations']} "
                        f"iterations per step of 1/60 s: medians of {result['frames']} frames after "
                        f"{result['warmup']} warm-up frames.",
                        ("test", "sim", "tess", "render", "total", "rate", "sim CPU", "total CPU", "tuning", "first"),
                        ("", "ms", "ms", "ms", "ms", "FPS", "ms", "ms", "ms", "ms"))
    for r in result["rows"]:
        sizes.add_row(*(str(r[k]) for k in ("test", "patches", "perturbations", "particles", "constraints")))
        times.add_row(str(r["test"]), *(_ms(r[k], 1) for k in ("simulation_ms", "tessellation_ms", "render_ms",
                                                                 "total_ms")),
                      f"{r['fps']:.1f}", _ms(r["simulation_cpu_ms"], 1), _ms(r["total_cpu_ms"], 1),
                      _ms(r["tuning_ms"], 0), _ms(r["first_frame_ms"], 0))
    return sizes, times


def scale_table(result: dict) -> Table:
    """``bench scale``'s rows: one Chebyshev iteration per mesh, order and material."""
    out = bench_table(f"One Chebyshev iteration on {result['device']}, {result['precision']}; the copy kernel "
                      f"moves {result['copy_bandwidth_GB_per_s']:.1f} GB/s.",
                      ("mesh", "order", "model", "tets", "time", "per tet", "CPU", "local", "tuning", "bytes",
                       "rate", "roof", "fused"),
                      ("", "", "", "", "ms", "ns", "ns", "%", "ms", "MB", "GB/s", "", "×"),
                      names=("mesh", "order", "model"))
    for r in result["rows"]:
        fused = r.get("local_kernels")
        out.add_row(escape(r["mesh"]), r["order"], escape(r["material"]), str(r["tets"]),
                    f"{r['ms_per_iteration']:.3f}", f"{r['ns_per_tet_iteration']:.0f}",
                    _ms(r["cpu_ns_per_tet_iteration"], 0),
                    "—" if r["local_fraction"] is None else f"{100 * r['local_fraction']:.0f}",
                    _ms(r["tuning_ms"], 0), f"{r['bytes_per_iteration'] / 1e6:.2f}", f"{r['GB_per_s']:.2f}",
                    f"{r['roofline_fraction']:.3f}", "—" if fused is None else f"{fused['speedup']:.2f}")
    return out


def peers_table(result: dict) -> Table:
    """``bench peers``'s solvers: time per iteration, iterations and time to each error level."""
    out = bench_table(f"{escape(Path(result['mesh']).name)}: {result['tets']} tets, E = {result['youngs_modulus']:g} "
                      f"Pa, ν = {result['poisson_ratio']}, h = 1/30 s, {result['device']}.",
                      ("solver", "per it", "CPU per it", "→1e-2", "→1e-3", "→1e-2", "→1e-3"),
                      ("", "ms", "ms", "it", "it", "ms", "ms"), names=("solver",))
    iterations = result["iterations"]
    for name, r in result["solvers"].items():
        its, ms = r["iterations_to"], r["ms_to"]
        out.add_row(escape(name), f"{r['ms_per_iteration']:.3f}", _ms(r["cpu_ms_per_iteration"], 3),
                    *[f"> {iterations}" if its[t] is None else str(its[t]) for t in ("1e-2", "1e-3")],
                    *[_ms(ms[t], 0) for t in ("1e-2", "1e-3")])
    return out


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
        for table in frames_tables(result):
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
        console.print(scale_table(result))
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
        console.print(peers_table(result))
        wrote(json_path, plot)

    guard(action)
