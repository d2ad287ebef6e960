"""``frepd bench convergence``: the standard one-step convergence test of the global steps."""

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
    fail,
    resolve_device,
    write_json_output,
    wrote,
)
from frepd.errors import FrepdInputError
from frepd.io.atomic import atomic_path, check_output_path


def _floats(values: list[float], extra: list[str], option: str) -> list[float]:
    out = list(values)
    for token in extra:
        try:
            out.append(float(token))
        except ValueError:
            fail(f"unexpected argument '{token}' (after {option} give numbers only)")
    return out


def convergence_tables(result: dict, mesh_name: str) -> list[Table]:
    """``bench convergence``'s iterations to each error level per stiffness and solver, and the
    dropped object's iterations per step when it was run with a tolerance."""
    from frepd.bench.convergence import DROP_STEPS

    steps = bench_table(f"One step of {escape(mesh_name)} ({result['vertices']} vertices, {result['tets']} tets) on "
                        f"{result['device']}: iterations to each relative error.",
                        ("s", "solver", "→1e-2", "→1e-3", "→1e-4", "per it", "per tet", "ρ", "restarts"),
                        ("Pa", "", "it", "it", "it", "ms", "µs", "", ""), names=("solver",))
    for case in result["cases"]:
        for name, run in case["solvers"].items():
            its = run["iterations_to"]
            counts = [str(its[t]) if its[t] is not None else "—" for t in its]
            steps.add_row(f"{case['stiffness']:g}", escape(name), *counts,
                          f"{run['ms_per_iteration']:.3f}", f"{run['us_per_tet_iteration']:.3f}",
                          "" if run["rho"] is None else f"{run['rho']:.6f}", str(run["restarts"]))
        if "best_hand_picked" in case:
            b = case["best_hand_picked"]
            steps.add_row(f"{case['stiffness']:g}", "best hand-picked ρ", *[str(b[t]) for t in b], "", "", "", "")
    if not any("dropped" in case for case in result["cases"]):
        return [steps]
    drops = bench_table(f"The object dropped on the ground, {DROP_STEPS} steps of 1/60 s.",
                        ("s", "stop", "mean", "last 10", "most", "per step", "failed"),
                        ("Pa", "", "it", "it", "it", "ms", "steps"), names=("stop",))
    for case in result["cases"]:
        for run in case["dropped"]:
            stop = f"K = {run['iterations_limit']}" if run["tolerance"] is None else f"tol {run['tolerance']:g}"
            drops.add_row(f"{case['stiffness']:g}", stop, f"{run['mean_iterations']:.1f}",
                          f"{run['last_10_mean_iterations']:.1f}", str(run["max_iterations"]),
                          f"{run['mean_ms_per_step']:.2f}", str(run["failed_steps"]))
    return [steps, drops]


@bench_app.command(
    "convergence",
    context_settings={"allow_extra_args": True, "ignore_unknown_options": False},
)
def bench_convergence(
    ctx: typer.Context,
    mesh: Path = typer.Option(..., help="Closed surface (tetrahedralized) or tet-mesh file, used as is."),
    stiffness: list[float] = typer.Option([1e4, 1e5, 1e6], help="Stiffness s in Pa (several values allowed)."),
    solvers: str = typer.Option("jacobi,chebyshev,direct,direct+chebyshev,cg", help="Comma-separated global steps."),
    iterations: int = typer.Option(400, min=2, help="Iterations of the one step."),
    device: str = typer.Option("cpu", help="cpu, cuda or auto."),
    precision: str = typer.Option("float32", help="float32 or float64."),
    sweep: bool = typer.Option(False, help="Also run Chebyshev with hand-picked ρ (best_hand_picked)."),
    quality: bool = typer.Option(False, help="TetGen quality refinement when tetrahedralizing a surface."),
    mesher: str = typer.Option("tetgen", help="tetgen (keeps boundary faces) or ftetwild (repairs, remeshes)."),
    json_path: Path | None = typer.Option(None, "--json", help=JSON_HELP),
    plot: Path | None = typer.Option(None, help="Where to write a convergence plot (PNG)."),
    tolerance: float | None = typer.Option(
        None, help="Also drop the object on the ground: iterations and ms per step with fixed K and with this "
                   "relative gradient tolerance (K is then the limit)."),
) -> None:
    """The standard stretched-and-twisted one-step test (docs/design.md, "Convergence test")."""
    from frepd.bench.convergence import plot_convergence, run_convergence
    from frepd.solvers.pd import METHODS

    stiffnesses = _floats(stiffness, ctx.args, "--stiffness")
    names = [s.strip() for s in solvers.split(",") if s.strip()]
    if not names:
        fail(f"--solvers is empty; give a comma-separated list from {', '.join(METHODS)}")
    unknown = [n for n in names if n not in METHODS]
    if unknown:
        fail(f"unknown solver '{unknown[0]}' in --solvers; choose from {', '.join(METHODS)}")
    if any(s <= 0 for s in stiffnesses):
        fail("--stiffness values must be positive (Pa)")
    if tolerance is not None and not 0 < tolerance < 1:
        fail(f"--tolerance must lie in (0, 1), got {tolerance}")
    try:
        check_json_output(json_path)
        if plot is not None:
            check_output_path(plot, (".png",), option="--plot")
        dev = resolve_device(device)
        with console.status("benchmarking") as status:
            result = run_convergence(mesh, stiffnesses, names, iterations, dev, precision, sweep, quality,
                                     mesher, progress=lambda msg: status.update(msg), tolerance=tolerance)
    except FrepdInputError as exc:
        fail(str(exc))
    write_json_output(json_path, result)
    if plot is not None:
        with atomic_path(plot) as tmp:
            plot_convergence(result, tmp)
    for table in convergence_tables(result, Path(mesh).name):
        console.print(table)
    wrote(json_path, plot)
