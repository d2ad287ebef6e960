"""``frepd demo``: the main job on the bundled default scene."""

from __future__ import annotations

from pathlib import Path

import typer

from frepd.cli.app import app, console, guard, resolve_device


@app.command()
def demo(
    output: Path = typer.Option(Path("out/demo"), "-o", "--output", help="Run directory to write."),
    frames: int = typer.Option(90, min=2, help="Frames (at 30 fps)."),
    width: int = typer.Option(480), height: int = typer.Option(360),
    device: str = typer.Option("auto", help="cpu, cuda or auto."),
    method: str = typer.Option("chebyshev", help="Global step."),
    iterations: int = typer.Option(64, min=1, help="PD iterations per step."),
) -> None:
    """The main job on the bundled default scene: spot, a free-form solid with a bump or dent on
    every patch, dropped on the ground. Writes video.mp4, images/, stats.json, stats.jsonl, states.npz."""
    from rich.progress import Progress

    from frepd.run import DEFAULT_MATERIAL, RunSettings, default_object, simulate

    def action():
        settings = RunSettings(frames=frames, width=width, height=height, device=resolve_device(device),
                               method=method, iterations=iterations)
        with Progress(console=console) as bar:
            task = bar.add_task("simulating and rendering", total=frames)
            summary = simulate(default_object(), DEFAULT_MATERIAL, output, settings,
                               progress=lambda done, total: bar.update(task, completed=done))
        console.print(f"wrote {output}/: video.mp4, images/, stats.json — {summary['mean_sim_ms_per_frame']:.0f} ms "
                      f"simulation and {summary['mean_render_ms_per_frame']:.0f} ms rendering per frame on "
                      f"{summary['device']}")

    guard(action)
