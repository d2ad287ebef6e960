"""``frepd view``: the interactive browser viewer of a scene (docs/viewer.md)."""

from __future__ import annotations

import threading
from pathlib import Path

import typer

from frepd.cli.app import app, console, guard, resolve_device

GRAB_SLOTS = 24  # attachment slots: a grab holds three, so eight grabs at once (gizmos plus pointer drags)


@app.command()
def view(
    scene: str = typer.Argument(..., help="Scene file (.toml) or bundled scene name (frepd run --list)."),
    port: int = typer.Option(8080, min=0, max=65535, help="Port (the next free one if taken; 0: any)."),
    host: str = typer.Option("127.0.0.1", help="Address to bind; 0.0.0.0 serves every network interface."),
    device: str = typer.Option("auto", help="cpu, cuda or auto."),
    level: int = typer.Option(6, min=1, max=16, help="Initial tessellation level (L² triangles per patch)."),
    paused: bool = typer.Option(False, help="Start paused."),
    benchmark_seconds: float = typer.Option(0.0, min=0.0, help="Serve nothing: run simulation and tessellation "
                                            "unpaced for this long, print the rates and exit."),
    json_out: Path | None = typer.Option(None, "--json", help="With --benchmark-seconds: write the rates here."),
) -> None:
    """Simulate a scene live in the browser: click the surface to grab it, drag to pull it, change
    solver settings on the fly. Ctrl-C stops the server."""

    def action():
        from frepd.io.atomic import check_output_path, write_json_atomic
        from frepd.scene import SceneSim, load_scene
        from frepd.viewer import Viewer, measure_rate
        from frepd.viewer.server import check_host

        if json_out is not None:
            check_output_path(json_out, suffixes=(".json",), option="--json")
        if benchmark_seconds == 0:
            check_host(host)  # before the scene is built: a wrong address fails at once
        dev = resolve_device(device)
        sim = SceneSim(load_scene(scene), device=dev, grab_slots=GRAB_SLOTS)
        if benchmark_seconds > 0:
            with console.status("tuning ρ/γ and measuring"):
                result = measure_rate(sim, level, benchmark_seconds, dev)
            result["scene"], result["device"] = scene, dev
            console.print(
                f"{scene} on {dev}, level {level} ({result['vertices']} vertices): "
                f"{result['rate_fps']:.1f} frames/s of simulation plus tessellation "
                f"(simulation {result['simulation_fps']:.1f}/s at {result['sim_ms_per_frame']:.1f} ms per frame, "
                f"{result['ms_per_step']:.1f} ms per step; tessellation {result['tessellation_fps']:.1f}/s at "
                f"{result['tessellation_ms']:.1f} ms); CPU time per frame: simulation "
                f"{result['sim_cpu_ms_per_frame']:.1f} ms, tessellation {result['tessellation_cpu_ms']:.1f} ms, "
                f"{result['idle_rate_fps']:.1f} frames/s with a core each (load average {result['load_average']:.1f})")
            if json_out is not None:
                write_json_atomic(json_out, result)
            return
        viewer = Viewer(sim, host=host, port=port, level=level, device=dev)
        viewer.loop.paused = paused
        viewer.start()
        console.print(f"frepd viewer of {scene} at [bold]{viewer.url}[/] — Ctrl-C stops it", highlight=False)
        try:
            threading.Event().wait()  # the work happens on the viewer's threads until Ctrl-C
        except KeyboardInterrupt:
            pass
        finally:
            viewer.stop()
        console.print("viewer stopped")

    guard(action)
