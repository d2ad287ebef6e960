"""``frepd bench iteration``: the cost of one iteration, convergence check every 8 vs 1, coarse
correction on vs off."""

from __future__ import annotations

from pathlib import Path

import typer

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


@bench_app.command("iteration")
def bench_iteration(
    mesh: Path | None = typer.Option(None, help="Tet mesh or closed surface (default: frepd's bundled spot_tets.vtk)."),
    iterations: int = typer.Option(64, min=1, help="Chebyshev iterations per timed step."),
    repeats: int = typer.Option(5, min=1, help="Timed rounds; the variants take turns in each."),
    device: str = typer.Option("cpu", help="cpu, cuda or auto."),
    mesher: str = typer.Option("tetgen", help="tetgen or ftetwild, for a surface mesh."),
    json_path: Path | None = typer.Option(None, "--json", help=JSON_HELP),
) -> None:
    """ms per iteration and µs per tet-iteration of the Chebyshev step, check every 8 / 1, coarse on / off."""
    from frepd.bench.iteration import run_iteration_bench
    from frepd.run import bundled

    def action():
        check_json_output(json_path)
        source = bundled("spot_tets.vtk") if mesh is None else mesh
        result = run_iteration_bench(source, iterations, repeats, resolve_device(device), mesher=mesher)
        write_json_output(json_path, result)
        console.print(f"{source.name}: {result['tets']} tets, {result['vertices']} vertices, {iterations} iterations, "
                      f"{result['device']}, {result['clock']} time, load {result['load_average']:.1f}", highlight=False)
        for r in result["rows"]:
            console.print(f"  check every {r['check_every']}, coarse {'on ' if r['coarse'] else 'off'}: "
                          f"{r['ms_per_iteration']:.3f} ms per iteration, {r['us_per_tet_iteration']:.3f} µs per "
                          f"tet-iteration (median {r['median_us_per_tet_iteration']:.3f})", highlight=False)
        wrote(json_path)

    guard(action)
