"""``frepd demo``: the main job, ``frepd run spot-drop``."""

from __future__ import annotations

from pathlib import Path

import typer

from frepd.cli.app import app
from frepd.cli.run import SET_HELP, run_command


@app.command()
def demo(
    output: Path = typer.Option(Path("out/demo"), "-o", "--output", "--out", help="Run directory to write."),
    frames: int | None = typer.Option(None, min=1, help="Frames (default 90, at 30 fps)."),
    device: str | None = typer.Option(None, help="cpu, cuda or auto (default auto)."),
    resume: bool = typer.Option(False, help="Continue an interrupted demo from its last checkpoint."),
    overwrite: bool = typer.Option(True, help="Replace an earlier demo run in the output folder."),
    quiet: bool = typer.Option(False, help="No progress bar and no closing line."),
    overrides: list[str] = typer.Option([], "--set", help=SET_HELP),
) -> None:
    """The main job: the bundled scene spot-drop (spot, a free-form solid with a bump or dent on
    every patch, dropped on the ground), simulated and ray cast into a run directory."""
    run_command("spot-drop", output, frames, device, resume, quiet, overrides, overwrite)
