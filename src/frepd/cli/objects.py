"""``frepd make``, ``export`` and ``render``: free-form objects, their meshes and pictures."""

from __future__ import annotations

from pathlib import Path

import typer

from frepd.cli.app import app, console, guard, resolve_device
from frepd.errors import FrepdInputError


@app.command()
def make(
    surface: Path | None = typer.Argument(None, help="Surface (OBJ/PLY/STL) or tet mesh to build the object on."),
    output: Path = typer.Option(..., "-o", "--output", help="The .frep file to write."),
    solid: bool = typer.Option(True, "--solid/--shell", help="A solid (closed surface) or a shell."),
    perturbations: int | None = typer.Option(None, "--perturbations", help="Total perturbations, spread evenly."),
    per_patch: int | None = typer.Option(None, "--per-patch", help="Perturbations on every patch."),
    amplitude: float = typer.Option(0.3, help="Amplitude relative to the perturbation's in-plane radius."),
    seed: int = typer.Option(0, help="Random seed (the output is reproducible)."),
    paper_test: int | None = typer.Option(None, help="Write the paper's test object 1, 2 or 3 instead."),
    inline: bool = typer.Option(False, help="Store the base mesh inside the .frep instead of by path."),
) -> None:
    """Make a valid free-form object: seeded perturbations whose supports fit their patches."""
    from frepd.geometry.generate import object_from_mesh, paper_test_object, random_perturbations
    from frepd.io.frep_format import save_frep

    def action():
        if paper_test is not None:
            obj, mesh_file = paper_test_object(paper_test), None
        else:
            if surface is None:
                raise FrepdInputError("give a SURFACE mesh or --paper-test N")
            obj = object_from_mesh(surface, "solid" if solid else "shell")
            count = perturbations if perturbations is not None or per_patch is not None else obj.patch_count
            obj.perturbations = random_perturbations(obj, count if per_patch is None else None, per_patch,
                                                     amplitude, seed)
            mesh_file = None if inline else surface
        save_frep(obj, output, mesh_file)
        console.print(f"wrote {output}: {obj.kind}, {obj.patch_count} patches, {obj.perturbation_count} perturbations")

    guard(action)


def _states_for(source: Path | None, vertex_count: int):
    from frepd.io.export import load_states

    if source is None:
        return None
    return load_states(source / "states.npz" if source.is_dir() else source, vertex_count)


def _object_and_states(target: Path, state: Path | None):
    """A .frep file (optionally with a state file) or a run directory → (object, frames or None)."""
    from frepd.io.frep_format import load_frep

    if target.is_dir():
        obj, _, _ = load_frep(target / "object.frep")
        return obj, _states_for(target, len(obj.vertices))
    obj, _, _ = load_frep(target)
    return obj, _states_for(state, len(obj.vertices))


@app.command("export")
def export_cmd(
    target: Path = typer.Argument(..., help="OBJECT.frep or a run directory."),
    output: Path = typer.Option(..., "-o", "--output", help="OUT.obj, .ply, .glb, .usd or .usda."),
    state: Path | None = typer.Option(None, help="State file (.npz with q or frames) or run directory."),
    level: int = typer.Option(4, help="Tessellation level L (L² triangles per patch)."),
    frame: int = typer.Option(-1, help="Frame to export to OBJ/PLY/glTF (default: the last)."),
) -> None:
    """Tessellate the (deformed) free-form surface and write it; USD gets every frame, time-sampled."""
    from frepd.geometry.field import PatchField
    from frepd.geometry.tessellate import Tessellator
    from frepd.io.export import USD_SUFFIXES, write_mesh, write_usd_animation

    def action():
        obj, frames = _object_and_states(target, state)
        tess = Tessellator(PatchField(obj, "cpu", "float64"), level)
        positions = [None] if frames is None else list(frames)
        if output.suffix.lower() in USD_SUFFIXES:
            meshes = [tess.mesh(q) for q in positions]
            write_usd_animation(output, [m[0] for m in meshes], tess.faces, [m[2] for m in meshes])
        else:
            if not -len(positions) <= frame < len(positions):
                raise FrepdInputError(f"--frame {frame} is outside the {len(positions)} frames")
            V, F, N = tess.mesh(positions[frame])
            write_mesh(output, V, F, N)
        console.print(f"wrote {output}: {len(tess.faces)} triangles × {len(positions)} frame(s)")

    guard(action)


@app.command()
def render(
    target: Path = typer.Argument(..., help="OBJECT.frep or a run directory."),
    output: Path = typer.Option(..., "-o", "--output", help="OUT.png, .mp4 or .gif."),
    width: int = typer.Option(640), height: int = typer.Option(480),
    camera: str | None = typer.Option(None, help="'ex,ey,ez:tx,ty,tz[:fov]'; default: framed on the object."),
    state: Path | None = typer.Option(None, help="State file or run directory (positions to render)."),
    device: str = typer.Option("auto", help="cpu, cuda or auto."),
    mesh_level: int | None = typer.Option(None, help="Ray cast the level-L tessellation instead of the exact surface."),
    fps: float = typer.Option(30.0, help="Video frame rate."),
) -> None:
    """Ray cast the free-form surface (exactly, or its tessellation) to an image or a video."""
    import numpy as np

    from frepd.geometry.field import PatchField
    from frepd.geometry.tessellate import Tessellator
    from frepd.render.camera import Camera
    from frepd.render.output import VideoWriter, write_image
    from frepd.render.renderer import MeshRenderer, PatchRenderer

    def action():
        obj, frames = _object_and_states(target, state)
        dev = resolve_device(device)
        cam = Camera.parse(camera) if camera else None
        field = PatchField(obj, dev)
        positions = [obj.vertices] if frames is None else list(frames)
        ground = float(np.min([p[:, 1].min() for p in positions])) - 1e-3
        if mesh_level is not None:
            tess = Tessellator(field, mesh_level)
            V, F, N = tess.mesh()
            renderer = MeshRenderer(V, F, N, device=dev, ground=ground)

            def draw(q):
                V, _, N = tess.mesh(q)
                renderer.update(V, N)
                return renderer.render(width, height, cam)[0]
        else:
            renderer = PatchRenderer([field], ground=ground)

            def draw(q):
                field.update_frames(q)
                return renderer.render(width, height, cam)[0]
        if output.suffix.lower() == ".png":
            write_image(output, draw(positions[-1]))
        else:
            with VideoWriter(output, fps) as video:
                for q in positions:
                    video.append(draw(q))
        console.print(f"wrote {output} ({len(positions)} frame(s), {renderer.last_ms:.1f} ms for the last)")

    guard(action)
