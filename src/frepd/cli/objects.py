"""``frepd make``, ``export`` and ``render``: free-form objects, their meshes and pictures.

Every argument and the output path are checked before any work starts; outputs are written
atomically, so a refused or failed command leaves nothing behind."""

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
    amplitude: float = typer.Option(0.3, help="Amplitude relative to the perturbation's in-plane radius (0-10)."),
    seed: int = typer.Option(0, help="Random seed (the output is reproducible)."),
    paper_test: int | None = typer.Option(None, help="Write the paper's test object 1, 2 or 3 instead."),
    inline: bool = typer.Option(False, help="Store the base mesh inside the .frep instead of by path."),
    mesher: str = typer.Option("tetgen", help="Tetrahedralizer of a closed surface: tetgen (keeps every face as a "
                                              "patch) or ftetwild (tolerates self-intersections, remeshes; the "
                                              "mesh is stored inline)."),
    quality: bool = typer.Option(False, help="Quality tetrahedra (TetGen -q): more elements, better shaped."),
) -> None:
    """Make a valid free-form object: seeded perturbations whose supports fit their patches."""
    from frepd.geometry.generate import object_from_mesh, paper_test_object, random_perturbations
    from frepd.io.atomic import check_output_path
    from frepd.io.frep_format import save_frep
    from frepd.io.meshes import MESHERS

    def action():
        check_output_path(output, (".frep",))
        if perturbations is not None and per_patch is not None:
            raise FrepdInputError("give --perturbations N or --per-patch K, not both")
        if mesher not in MESHERS:
            raise FrepdInputError(f"--mesher {mesher!r}: choose one of {', '.join(MESHERS)}")
        if paper_test is not None:
            if surface is not None:
                raise FrepdInputError("give a SURFACE mesh or --paper-test N, not both")
            obj, mesh_file = paper_test_object(paper_test), None
        else:
            if surface is None:
                raise FrepdInputError("give a SURFACE mesh or --paper-test N")
            obj = object_from_mesh(surface, "solid" if solid else "shell", quality=quality, mesher=mesher)
            count = perturbations if perturbations is not None or per_patch is not None else obj.patch_count
            obj.perturbations = random_perturbations(obj, count if per_patch is None else None, per_patch,
                                                     amplitude, seed)
            # a remeshed or quality-refined solid is not what loading the surface again gives: store it
            by_path = not inline and (not solid or (mesher == "tetgen" and not quality))
            mesh_file = surface if by_path else None
        save_frep(obj, output, mesh_file)
        console.print(f"wrote {output}: {obj.kind}, {obj.patch_count} patches, {obj.perturbation_count} perturbations")

    guard(action)


def _run_object(run: Path, name: str | None) -> tuple[str, slice, Path]:
    """Object ``name`` of run directory ``run`` (default: its only one): (name, its particle
    range in the run's states, the states file)."""
    import numpy as np

    states = run / "states.npz"
    if not states.is_file():
        raise FrepdInputError(f"'{run}' is not a run directory (it has no states.npz); give a run directory "
                              "that `frepd run` wrote, or an OBJECT.frep")
    try:
        with np.load(states) as data:
            names = [str(n) for n in data["object_names"]]
            ranges = np.asarray(data["object_ranges"], dtype=np.int64).reshape(-1, 2)
    except Exception as exc:  # numpy raises many types for bad files
        raise FrepdInputError(f"'{states}' is not a run's state file (no object names and ranges): "
                              f"{type(exc).__name__}") from None
    if name is None and len(names) != 1:
        raise FrepdInputError(f"run '{run}' holds {len(names)} objects ({', '.join(names)}); choose one with "
                              "--object NAME")
    name = names[0] if name is None else name
    if len(ranges) != len(names):
        raise FrepdInputError(f"'{states}' names {len(names)} objects but holds {len(ranges)} particle ranges; "
                              "it is not a state file frepd run wrote")
    if name not in names:
        raise FrepdInputError(f"run '{run}' has no object '{name}'; its objects: {', '.join(names)}")
    start, stop = ranges[names.index(name)]
    return name, slice(int(start), int(stop)), states


def _states_for(source: Path | None, vertex_count: int, name: str | None):
    """Frames (F×N×3) from a state file or a run directory (object ``name``), or None."""
    from frepd.io.export import load_states

    if source is None:
        return None
    if not source.is_dir():
        return load_states(source, vertex_count)
    _, part, states = _run_object(source, name)
    if part.stop - part.start != vertex_count:
        raise FrepdInputError(f"the run's object in '{source}' has {part.stop - part.start} vertices, the object "
                              f"{vertex_count}; give the run's own object or choose another with --object NAME")
    return load_states(states, None)[:, part]


def _object_and_states(target: Path, state: Path | None, name: str | None):
    """A .frep file (optionally with a state file or run directory) or a run directory (its object
    ``name``, default its only one) → (object, frames or None)."""
    from frepd.io.frep_format import load_frep

    if target.is_dir():
        name = _run_object(target, name)[0]
        obj, _, _ = load_frep(target / "objects" / f"{name}.frep")
        return obj, _states_for(target if state is None else state, len(obj.vertices), name)
    if name is not None and (state is None or not state.is_dir()):
        raise FrepdInputError("--object picks an object of a run directory: give the run directory (as the "
                              "target or as --state), or leave --object out")
    obj, _, _ = load_frep(target)
    return obj, _states_for(state, len(obj.vertices), name)


OBJECT_OPTION = typer.Option(None, "--object", help="The object of a run with several (its name in the scene).")


@app.command("export")
def export_cmd(
    target: Path = typer.Argument(..., help="OBJECT.frep or a run directory."),
    output: Path = typer.Option(..., "-o", "--output", help="OUT.obj, .ply, .glb, .gltf, .usd, .usda or .usdc."),
    state: Path | None = typer.Option(None, help="State file (.npz with q or frames) or run directory."),
    level: int = typer.Option(4, help="Tessellation level L (L² triangles per patch), 1 to 64."),
    frame: int = typer.Option(-1, help="Frame to export to OBJ/PLY/glTF (default: the last)."),
    object_name: str | None = OBJECT_OPTION,
) -> None:
    """Tessellate the (deformed) free-form surface and write it; USD gets every frame, time-sampled."""
    from frepd.geometry.field import PatchField
    from frepd.geometry.tessellate import Tessellator
    from frepd.io.atomic import check_output_path
    from frepd.io.export import MESH_SUFFIXES, USD_SUFFIXES, write_mesh, write_usd_animation

    def action():
        check_output_path(output, MESH_SUFFIXES + USD_SUFFIXES)
        resolve_device("cpu")  # quiet Warp: tessellation runs on the CPU in float64
        obj, frames = _object_and_states(target, state, object_name)
        positions = [None] if frames is None else list(frames)
        usd = output.suffix.lower() in USD_SUFFIXES
        if not usd and not -len(positions) <= frame < len(positions):
            raise FrepdInputError(f"--frame {frame} is outside the {len(positions)} frame(s); give 0 to "
                                  f"{len(positions) - 1}, or -1 for the last")
        tess = Tessellator(PatchField(obj, "cpu", "float64"), level)
        if usd:
            meshes = [tess.mesh(q) for q in positions]
            write_usd_animation(output, [m[0] for m in meshes], tess.faces, [m[2] for m in meshes])
        else:
            V, F, N = tess.mesh(positions[frame])
            write_mesh(output, V, F, N)
        console.print(f"wrote {output}: {len(tess.faces)} triangles × {len(positions) if usd else 1} frame(s)")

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
    fps: float = typer.Option(30.0, help="Video frame rate (MP4 up to 240, GIF up to 50)."),
    object_name: str | None = OBJECT_OPTION,
) -> None:
    """Ray cast the free-form surface (exactly, or its tessellation) to an image or a video."""
    import numpy as np

    from frepd.geometry.field import PatchField
    from frepd.geometry.tessellate import Tessellator
    from frepd.io.atomic import check_output_path
    from frepd.precision import check_device
    from frepd.render.camera import Camera
    from frepd.render.output import (
        IMAGE_SUFFIXES,
        VIDEO_SUFFIXES,
        VideoWriter,
        check_fps,
        check_image_size,
        write_image,
    )
    from frepd.render.renderer import MeshRenderer, PatchRenderer

    def action():
        check_output_path(output, IMAGE_SUFFIXES + VIDEO_SUFFIXES)
        video = output.suffix.lower() in VIDEO_SUFFIXES
        if video:
            check_fps(fps, output.suffix.lower())
        check_image_size(width, height)
        cam = Camera.parse(camera) if camera else None
        dev = resolve_device(device if device == "auto" else check_device(device))
        obj, frames = _object_and_states(target, state, object_name)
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
        if video:
            with VideoWriter(output, fps) as writer:
                for q in positions:
                    writer.append(draw(q))
        else:
            write_image(output, draw(positions[-1]))
        console.print(f"wrote {output} ({len(positions) if video else 1} frame(s), {renderer.last_ms:.1f} ms "
                      "for the last)")

    guard(action)
