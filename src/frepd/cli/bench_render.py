"""``frepd bench render``: tessellation and ray-casting times of a free-form object."""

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
from frepd.errors import FrepdInputError


@bench_app.command("render")
def bench_render(
    obj: Path = typer.Option(..., "--object", help="OBJECT.frep (e.g. src/frepd/data/paper_test1.frep)."),
    sizes: str = typer.Option("640x480,1280x720", help="Comma-separated image sizes WxH."),
    level: int = typer.Option(8, help="Tessellation level for the mesh path and its timing."),
    device: str = typer.Option("cpu", help="cpu, cuda or auto."),
    repeats: int = typer.Option(3, min=1, help="Timed repeats (median reported)."),
    json_path: Path | None = typer.Option(None, "--json", help=JSON_HELP),
    images: Path | None = typer.Option(None, help="Folder for the rendered pictures."),
    supersample: int = typer.Option(1, min=1, max=8, help="Rays per pixel side (1: one ray per pixel; 2: 2×2 AA)."),
) -> None:
    """Tessellation and exact / mesh ray-casting times of a deformed free-form object."""
    from frepd.bench.render import run_render_bench
    from frepd.io.atomic import check_output_path

    def action():
        check_json_output(json_path)
        if images is not None:
            check_output_path(images, option="--images", directory=True)
        try:
            parsed = [tuple(int(v) for v in s.lower().split("x")) for s in sizes.split(",")]
        except ValueError:
            raise FrepdInputError(f"--sizes must look like 640x480,1280x720, got {sizes!r}") from None
        result = run_render_bench(obj, parsed, level, resolve_device(device), repeats, images, supersample)
        write_json_output(json_path, result)
        t = result["tessellation"]
        console.print(f"{obj.name}: {result['patches']} patches, {result['perturbations']} perturbations, "
                      f"{result['device']}, {supersample}×{supersample} rays per pixel")
        console.print(f"tessellation L={t['level']}: {t['triangles']} triangles in {t['ms']:.1f} ms")
        for r in result["renders"]:
            console.print(f"{r['width']}×{r['height']}: exact {r['exact_ms']:.1f} ms, mesh {r['mesh_ms']:.1f} ms")
        wrote(json_path)

    guard(action)
