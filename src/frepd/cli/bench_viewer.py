"""``frepd bench viewer``: the rate of the viewer's simulation plus tessellation on a scene."""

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


@bench_app.command("viewer")
def bench_viewer(
    scene: str = typer.Argument("paper-test-1", help="Scene file (.toml) or bundled scene name."),
    level: int = typer.Option(8, min=1, max=16, help="Tessellation level (L² triangles per patch)."),
    frames: int = typer.Option(150, min=1, help="Simulated frames to measure (after one warm-up frame)."),
    device: str = typer.Option("cpu", help="cpu, cuda or auto."),
    json_path: Path | None = typer.Option(None, "--json", help=JSON_HELP),
) -> None:
    """Frames per second of the viewer's simulation thread plus its tessellation thread (no
    browser), with ms per frame of each and the machine's load."""

    def action():
        from frepd.bench.viewer import run_viewer_bench

        check_json_output(json_path)
        dev = resolve_device(device)
        with console.status(f"{scene}: tuning ρ/γ, then {frames} frames"):
            r = run_viewer_bench(scene, level, frames, dev)
        console.print(
            f"{scene} on {dev}, level {level} ({r['vertices']} vertices), {r['frames']} frames: "
            f"[bold]{r['rate_fps']:.1f} frames/s[/] of simulation plus tessellation", highlight=False)
        console.print(
            f"simulation {r['sim_ms_per_frame']:.1f} ms per frame (CPU {r['sim_cpu_ms_per_frame']:.1f}; "
            f"{r['ms_per_step']:.1f} ms per step, {r['iterations_per_step']:.0f} iterations); tessellation "
            f"{r['tessellation_ms']:.1f} ms per frame (CPU {r['tessellation_cpu_ms']:.1f}; a kernel pass: "
            f"{r['kernel_tessellation_ms']:.1f} ms); {r['idle_rate_fps']:.1f} frames/s with a core each",
            highlight=False)
        console.print(f"load average before {r['load_before'][0]:.2f}, after {r['load_after'][0]:.2f} "
                      f"({r['machine']})", highlight=False)
        write_json_output(json_path, r)
        wrote(json_path)

    guard(action)
