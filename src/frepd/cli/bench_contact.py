"""``frepd bench contact``: the cost of contact per frame and the intersections it leaves."""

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


def _case(row: dict) -> str:
    return f"pile of {row['cows']}" if row["case"] == "pile" else f"twist {row['vertices']}"


def _number(value: float | int | None, scale: float = 1.0, digits: int = 1) -> str:
    return "—" if value is None else f"{scale * value:.{digits}f}"


def contact_tables(result: dict) -> tuple[Table, Table]:
    """The times and the contact numbers of ``bench contact``'s rows, each under 100 columns."""
    times = bench_table(f"Time per frame on {result['device']}, {result['precision']}, {result['method']}, "
                        f"{result['iterations']} iterations per step (Newton: VBD, 4): medians of "
                        f"{result['frames']} (pile) / {result['twist_frames']} (twist) frames after a warm-up frame "
                        "(late: of their last third, CPU time on the CPU); per element: CPU µs per tet or "
                        "triangle per frame, per it: ns per element-iteration.",
                        ("case", "solver", "contact", "elements", "frame", "CPU", "late", "per element", "per it",
                         "first"),
                        ("", "", "", "", "ms", "ms", "ms", "µs", "ns", "ms"), names=("case", "solver", "contact"))
    checks = bench_table("Contact per frame (pairs: the most in a frame's last step; detections and bound hits: "
                         "medians per frame; clear: the smallest clearance) and, over the measured frames, the "
                         "float64 checker's intersecting triangle pairs (between bodies and within one, the most "
                         "in a frame, at the end) and smallest distance between bodies.",
                         ("case", "solver", "contact", "pairs", "detect", "hits", "overflow", "clear", "dist",
                          "between", "self", "end"),
                         ("", "", "", "", "", "", "", "mm", "mm", "", "", ""), names=("case", "solver", "contact"))
    for r in result["rows"]:
        name = (_case(r), escape(r["solver"].replace(" VBD", "")), "on" if r["contact"] else "off")
        elements = r.get("tets", r.get("triangles"))
        times.add_row(*name, f"{elements} {'tets' if r['case'] == 'pile' else 'tris'}", _number(r["ms_per_frame"]),
                      _number(r["cpu_ms_per_frame"]), _number(r["late_ms_per_frame"]),
                      _number(r["us_per_element_frame"], digits=2),
                      _number(r["ns_per_element_iteration"], digits=0), _number(r["first_frame_ms"], digits=0))
        checks.add_row(*name, _number(r["max_pairs"], digits=0), _number(r["detections_per_frame"], digits=0),
                       _number(r["bound_hits_per_frame"], digits=0), _number(r["overflows"], digits=0),
                       _number(r["min_clearance_m"], 1e3, 2), _number(r["smallest_distance_m"], 1e3, 2),
                       str(r["max_intersections_between"]), str(r["max_intersections_self"]),
                       str(r["final_intersections"]))
    return times, checks


@bench_app.command("contact")
def bench_contact(
    cases: str = typer.Option("pile,twist", help="Comma-separated: pile (cows dropped on each other), twist "
                                                 "(Newton's cloth twist)."),
    cows: str = typer.Option("2,4", help="Comma-separated cow counts of the piles (8 and 16 take minutes)."),
    frames: int = typer.Option(6, help="Measured frames of each pile (after one warm-up frame)."),
    twist_frames: int = typer.Option(20, help="Measured frames of each twist (after one warm-up frame); the sheet "
                                              "first touches itself after ~27 frames at --twist-rate 3.14159."),
    cloth_vertices: int = typer.Option(50, help="Vertices along each side of the twist's cloth (Newton's: 50)."),
    twist_rate: float = typer.Option(1.0471975511965976, help="Turn rate of each pinned end (rad/s; Newton's: "
                                                              "π/3)."),
    pile_substeps: int = typer.Option(2, help="Steps per pile frame of 1/30 s."),
    twist_substeps: int = typer.Option(10, help="Steps per twist frame of 1/60 s (Newton's: 10)."),
    method: str = typer.Option("chebyshev", help="frepd's solver method."),
    iterations: int = typer.Option(64, help="frepd's iterations per step."),
    newton: bool = typer.Option(True, help="Also run the twist in NVIDIA Newton's VBD, when it is installed."),
    device: str = typer.Option("cpu", help="cpu, cuda or auto."),
    precision: str = typer.Option("float32", help="float32 or float64 (frepd)."),
    json_path: Path | None = typer.Option(None, "--json", help=JSON_HELP),
) -> None:
    """Contact on against off: ms per frame, contact pairs and bounds, and the intersections the float64
    checker finds, for piles of spot cows and a twisted cloth (frepd and NVIDIA Newton's VBD)."""
    from frepd.bench.contact import run_contact

    def action():
        check_json_output(json_path)
        try:
            counts = [int(c) for c in cows.split(",") if c.strip()]
        except ValueError:
            raise FrepdInputError(f"--cows must be comma-separated cow counts, got {cows!r}") from None
        chosen = tuple(c.strip() for c in cases.split(",") if c.strip())
        dev = resolve_device(device)
        with console.status("benchmarking") as status:
            result = run_contact(chosen, counts, frames, twist_frames, cloth_vertices, dev, precision, method,
                                 iterations, pile_substeps, twist_substeps, twist_rate, newton,
                                 progress=status.update)
        write_json_output(json_path, result)
        for table in contact_tables(result):
            console.print(table)
        for setting, s in result["scaling"].items():
            console.print(f"contact {setting}: per-tet frame time of {s['to_cows']} cows / {s['from_cows']} cows = "
                          f"{s['per_tet_ratio']:.2f}", highlight=False)
        console.print(f"frepd {result['frepd']}, Warp {result['warp']}"
                      + (f", Newton {result['newton']}" if result["newton"] else ""), highlight=False)
        wrote(json_path)

    guard(action)
