"""``frepd bench soak`` and ``frepd bench reliability``: a long run of a bundled scene, and the
reliability report (hostile inputs, soak, kill-and-resume, the extreme-parameter grid) written as
JSON and docs/reliability.md."""

from __future__ import annotations

import datetime
import json
import shlex
import sys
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
from frepd.cli.run import SET_HELP, parse_overrides
from frepd.errors import FrepdInputError

SOAK_OVERRIDES = {"output.video": False}
# the soak judges a body at rest at the solver's default tolerance: a looser one (spot-drop's 1e-2,
# chosen for its frame time) leaves a vibration of that tolerance, in float64 as in float32
SOAK_TOLERANCE = 1e-3


def _print_soak(result: dict) -> None:
    console.print(f"{result['scene']}: {result['steps']} of {result['requested_steps']} steps on {result['device']} "
                  f"in {result['wall_s']:.0f} s ({result['ms_per_step']:.1f} ms per step, mean iterations "
                  f"{result['mean_iterations']})")
    console.print(f"  first non-finite frame: {result['first_nan_frame']}, failed steps: {result['failed_steps']}, "
                  f"energy rise: {result['energy_growth']:.3g} of M·g·h", highlight=False)
    rest = "never at rest" if result["rest_s"] is None else f"at rest from {result['rest_s']:.3g} s"
    console.print(f"  {rest} (no vertex moving more than {result['rest_motion_m']:g} m for {result['rest_window_s']:g} "
                  f"s, not before {result['settle_s']:.3g} s), drift at rest: {result['drift_m']} m, rms speed at "
                  f"rest (median, largest): {result['rms_speed_at_rest_m_s']} m/s, moved after "
                  f"{result['settle_s']:.3g} s: {result['moved_after_settle_m']} m — "
                  f"{'passed' if result['passed'] else 'FAILED'}", highlight=False)
    if result["failure"]:
        console.print(f"  stopped: {result['failure']}", highlight=False, markup=False)


@bench_app.command("soak")
def bench_soak(
    scene: str = typer.Option("spot-drop", help="A bundled scene name or a scene .toml file."),
    steps: int = typer.Option(10_000, help="PD steps to run."),
    settle: float = typer.Option(5.0, help="Seconds before which the object is never taken to rest; drift is measured "
                                 "from the first frame after it whose rms speed stays below 0.1 mm/s for 1 s."),
    tolerance: float = typer.Option(SOAK_TOLERANCE, help="The solver's gradient tolerance for every step (the "
                                    "PDSolver default); 0 keeps the scene's own solver settings."),
    device: str = typer.Option("cpu", help="cpu, cuda or auto."),
    json_path: Path | None = typer.Option(None, "--json", help=JSON_HELP),
    overrides: list[str] = typer.Option([], "--set", help=SET_HELP),
) -> None:
    """Run a bundled scene for many steps with no input: no NaN, bounded energy, no drift at rest."""
    from rich.progress import Progress

    from frepd.bench.reliability import soak

    def action():
        check_json_output(json_path)
        if not 0 < steps <= 10_000_000:
            raise FrepdInputError(f"--steps {steps}: give 1 to 10000000 steps")
        if not 0 <= settle < 1e6:
            raise FrepdInputError(f"--settle {settle}: give seconds from 0")
        if not 0 <= tolerance < 1:
            raise FrepdInputError(f"--tolerance {tolerance}: give a gradient tolerance below 1, or 0 for the "
                                  "scene's own")
        solver = {"solver.tolerance": tolerance} if tolerance > 0 else {}
        with Progress(console=console, transient=True) as bar:
            task = bar.add_task("soaking", total=None)
            result = soak(scene, steps, {**SOAK_OVERRIDES, **solver, **parse_overrides(overrides)},
                          resolve_device(device), settle,
                          progress=lambda done, total: bar.update(task, completed=done, total=total))
        write_json_output(json_path, result)
        _print_soak(result)
        wrote(json_path)

    guard(action)


@bench_app.command("reliability")
def bench_reliability(
    json_path: Path | None = typer.Option(None, "--json", help=JSON_HELP),
    markdown_path: Path | None = typer.Option(None, "--markdown", help="The page to write (docs/reliability.md)."),
    corpus: Path = typer.Option(Path("tests/data/hostile"), help="The hostile-input folder (with expected.toml)."),
    soak_json: Path | None = typer.Option(None, "--soak", help="A `frepd bench soak` record to include."),
    grid_json: Path | None = typer.Option(None, "--grid", help="Report these grid rows (a JSON list, or an "
                                          "earlier report whose \"grid\" to take) instead of running the grid."),
    extremes: bool = typer.Option(True, help="Run the extreme-parameter grid (E, dt, starts, methods; a few "
                                  "minutes on a CPU)."),
    full_grid: bool = typer.Option(False, "--full-grid", help="The full grid: E every decade 1e3 … 1e9 Pa and five "
                                   "time steps (about four times longer)."),
    resume: bool = typer.Option(True, help="Kill and resume a `frepd run` (beam-twist, 40 frames) three times."),
) -> None:
    """Hostile inputs, the soak, kill-and-resume and the extreme-parameter grid, as JSON and as docs/reliability.md."""
    from rich.progress import Progress

    import frepd
    from frepd.bench import extremes as extreme_grid
    from frepd.bench import machine_description
    from frepd.bench.reliability import hostile_corpus, kill_and_resume
    from frepd.bench.reliability_page import markdown
    from frepd.io.atomic import check_output_path, write_text_atomic
    from frepd.io.meshes import existing_file

    def read_json(path: Path, option: str):
        try:
            return json.loads(existing_file(path, f"{option} file").read_text())
        except json.JSONDecodeError as exc:
            raise FrepdInputError(f"{option} {path} is not JSON ({exc.msg} at line {exc.lineno})") from None

    def action():
        check_json_output(json_path)
        if markdown_path is not None:
            check_output_path(markdown_path, (".md",), option="--markdown")
        soak_record = None if soak_json is None else read_json(soak_json, "--soak")
        grid = None if grid_json is None else read_json(grid_json, "--grid")
        if isinstance(grid, dict) and "grid" in grid:  # an earlier report: its rows
            grid = grid["grid"]
        if grid is not None and not (isinstance(grid, list) and grid and all(isinstance(r, dict) for r in grid)):
            raise FrepdInputError(f"--grid {grid_json} must hold a non-empty JSON list of rows (objects)")
        missing = [] if grid is None else [k for k in extreme_grid.ROW_KEYS if any(k not in r for r in grid)]
        if missing:
            raise FrepdInputError(f"--grid {grid_json}: every row needs the keys of frepd.bench.extremes.measure; "
                                  f"missing {', '.join(missing)}")
        console.print("hostile inputs ...")
        report = {"command": "frepd " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
                  "machine": machine_description(), "version": frepd.__version__,
                  "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
                  "hostile": hostile_corpus(corpus), "soak": soak_record, "grid": grid}
        if resume:
            console.print("kill and resume ...")
            report["resume"] = kill_and_resume()
        if grid is None and extremes:
            device = resolve_device("cpu")
            with Progress(console=console, transient=True) as bar:
                task = bar.add_task("extreme-parameter grid", total=None)
                report["grid"] = extreme_grid.grid(full_grid, device, lambda done, total: bar.update(
                    task, completed=done, total=total))
        if report["grid"] is not None:
            report["grid_summary"] = extreme_grid.summary(report["grid"])
        write_json_output(json_path, report)
        if markdown_path is not None:
            write_text_atomic(markdown_path, markdown(report))
        cases = report["hostile"]["cases"]
        console.print(f"hostile inputs: {sum(c['as_expected'] for c in cases)} of {len(cases)} as expected")
        for c in cases:
            if not c["as_expected"]:
                console.print(f"  {c['file']}: {c['outcome']}: {c['message']}", highlight=False, markup=False)
        if resume:
            console.print(f"kill and resume: {'bitwise equal' if report['resume']['passed'] else 'FAILED'} in "
                          f"{len(report['resume']['trials'])} trials")
        if soak_record is not None:
            _print_soak(soak_record)
        if report["grid"] is not None:
            g = report["grid_summary"]
            console.print(f"extreme-parameter grid: {g['finite']} of {g['cases']} finite, {g['energy_bounded']} "
                          f"energy bounded, {g['with_failed_steps']} with failed steps")
        wrote(json_path, markdown_path)

    guard(action)
