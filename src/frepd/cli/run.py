"""``frepd run``, ``frepd scene schema`` and ``frepd info``: scenes from the command line."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from frepd.cli.app import app, console, err_console, fail, guard, init_warp
from frepd.errors import FrepdInputError

scene_app = typer.Typer(no_args_is_help=True, help="Scene files (docs/scenes.md).")
app.add_typer(scene_app, name="scene")

SET_HELP = "Override a scene key, e.g. --set render.width=320 --set objects.0.material.density=500 (TOML values)."


def parse_overrides(items: list[str]) -> dict[str, object]:
    """``KEY=VALUE`` strings → {dotted key: TOML-parsed value}."""
    from frepd.scene.loader import parse_value

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise FrepdInputError(f"--set '{item}' is not KEY=VALUE (e.g. --set simulation.frames=30)")
        out[key.strip()] = parse_value(value.strip())
    return out


def run_command(source: str, out: Path, frames: int | None, device: str | None, resume: bool, quiet: bool,
                overrides: list[str], overwrite: bool = False) -> None:
    """Load, run and report a scene, as ``frepd run`` and ``frepd demo`` do."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        ProgressColumn,
        SpinnerColumn,
        TextColumn,
        TimeRemainingColumn,
    )
    from rich.text import Text

    from frepd.run import run_scene
    from frepd.scene import load_scene

    class Fps(ProgressColumn):
        def render(self, task) -> Text:
            return Text(f"{task.speed:5.1f} fps" if task.speed else "  –   fps", style="progress.data.speed")

    def action():
        scene = load_scene(source, parse_overrides(overrides))
        if quiet:
            return run_scene(scene, out, frames=frames, device=device, resume=resume, overwrite=overwrite)
        columns = [SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TextColumn("frames"), Fps(), TimeRemainingColumn()]
        # the bar starts with the run's first status line, after the checks that refuse bad input
        bar = Progress(*columns, console=console, transient=False)
        task = bar.add_task("starting", total=frames or scene.simulation.frames)

        def shown() -> Progress:
            if not bar.live.is_started:
                bar.start()
            return bar

        def status(text: str) -> None:
            shown().update(task, description=text or "simulating")

        def progress(done: int, total: int) -> None:
            shown().update(task, completed=done, total=total)

        try:
            return run_scene(scene, out, frames=frames, device=device, resume=resume, progress=progress,
                             status=status, overwrite=overwrite)
        finally:
            if bar.live.is_started:
                bar.stop()

    summary = guard(action)
    if summary["status"] == "failed":
        err_console.print(f"[bold red]error:[/] {summary['reason']}; {out}/ keeps the {summary['frames']} frames "
                          "before it", soft_wrap=True, highlight=False)
        raise typer.Exit(code=1)
    if summary["status"] == "interrupted":
        err_console.print(f"interrupted: {out}/ holds {summary['frames']} frames; continue with --resume",
                          highlight=False)
        raise typer.Exit(code=130)
    if summary["inverted_elements"]:
        err_console.print(f"[yellow]warning:[/] {summary['inverted_elements']} elements are inverted at the end: the "
                          f"steps did not keep the material's stiffness ({summary['unconverged_steps']} steps "
                          f"ended unconverged within {summary['max_iterations']} iterations); raise "
                          "solver.max_iterations (solver.iterations without a tolerance) or use the "
                          "direct+chebyshev global step", soft_wrap=True, highlight=False)
    if not quiet:
        console.print(f"wrote {out}/: {summary['frames']} frames, {summary['mean_sim_ms_per_frame']:.0f} ms "
                      f"simulation and {summary['mean_render_ms_per_frame']:.0f} ms rendering per frame on "
                      f"{summary['device']}, {summary['inverted_elements']} inverted elements at the end",
                      highlight=False)


@app.command("run")
def run_cmd(
    scene: str | None = typer.Argument(None, help="A scene .toml file or a bundled scene name (see --list)."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Run directory to write."),
    frames: int | None = typer.Option(None, min=1, help="Frames to write (default: the scene's)."),
    device: str | None = typer.Option(None, help="cpu, cuda or auto (default: the scene's)."),
    resume: bool = typer.Option(False, help="Continue the run in --out from its last checkpoint."),
    overwrite: bool = typer.Option(False, help="Replace an earlier run in --out."),
    quiet: bool = typer.Option(False, help="No progress bar and no closing line."),
    overrides: list[str] = typer.Option([], "--set", help=SET_HELP),
    list_scenes: bool = typer.Option(False, "--list", help="List the bundled scenes and exit."),
) -> None:
    """Simulate and render a scene into a run directory (stats.jsonl, summary.json, video.mp4,
    states.npz, objects/, checkpoints/)."""
    if list_scenes:
        from frepd.scene import bundled_scenes

        for name, description in bundled_scenes().items():
            console.print(f"{name:<14} {description}", highlight=False, soft_wrap=True)
        return
    if scene is None:
        fail("give a SCENE file or bundled name (frepd run --list shows them)")
    if out is None:
        fail("give the run directory with --out DIR")
    run_command(scene, out, frames, device, resume, quiet, overrides, overwrite)


@scene_app.command("schema")
def schema_cmd() -> None:
    """Print the JSON Schema of scene files."""
    from frepd.scene import scene_schema

    typer.echo(json.dumps(scene_schema(), indent=2))


def _version(module: str) -> str | None:
    from importlib import metadata

    try:
        return metadata.version(module)
    except metadata.PackageNotFoundError:
        return None


@app.command()
def info() -> None:
    """Versions, devices, whether CUDA is usable (and why not) and which optional extras are present."""
    import platform

    import numpy as np
    import warp as wp

    notes = init_warp()
    console.print(f"frepd   {_version('frepd')}", highlight=False)
    console.print(f"Warp    {wp.__version__}", highlight=False)
    console.print(f"Python  {platform.python_version()}", highlight=False)
    console.print(f"NumPy   {np.__version__}", highlight=False)
    devices = ", ".join(f"{d.alias} ({d.name})" for d in wp.get_devices())
    console.print(f"devices {devices}", highlight=False)
    if wp.is_cuda_available():
        console.print("CUDA    usable", highlight=False)
    else:
        reason = next((n.removeprefix("Warp CUDA warning: ") for n in notes if "CUDA" in n),
                      "Warp found no CUDA device")
        console.print(f"CUDA    not usable: {reason}", highlight=False, soft_wrap=True)
    extras = {"TetGen (tetgen)": "tetgen", "fTetWild (wildmeshing)": "wildmeshing", "USD (usd-core)": "usd-core",
              "viewer (viser)": "viser", "sweeps (ray)": "ray"}
    for label, dist in extras.items():
        version = _version(dist)
        console.print(f"extra   {label}: {version or 'not installed'}", highlight=False)
