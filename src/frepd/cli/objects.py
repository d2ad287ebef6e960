"""``frepd make``, ``export`` and ``render``: free-form objects, their meshes and pictures.

Every argument and the output path are checked before any work starts; outputs are written
atomically, so a refused or failed command leaves nothing behind."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import typer

from frepd.cli.app import app, console, guard, resolve_device
from frepd.errors import FrepdInputError
from frepd.render.renderer import DEFAULT_SUPERSAMPLE, MAX_SUPERSAMPLE

if TYPE_CHECKING:
    from frepd.render.camera import Camera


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


def _one_object(run: Path, name: str | None) -> int:
    """Index of object ``name`` of run directory ``run`` (default: its only one)."""
    from frepd.scene.stored import open_run

    stored = open_run(run)
    if name is None and len(stored.names) != 1:
        raise FrepdInputError(f"run '{run}' holds {len(stored.names)} objects ({', '.join(stored.names)}); choose "
                              "one with --object NAME")
    return 0 if name is None else stored.object_index(name)


def _objects_and_states(target: Path, state: Path | None, name: str | None):
    """A .frep file (optionally with a state file or run directory, its object ``name``) or a run
    directory (object ``name``, default every one) → [(object, its frames F×N×3 or None)]."""
    from frepd.io.export import load_states
    from frepd.io.frep_format import load_frep
    from frepd.scene.stored import open_run

    if target.is_dir():
        stored = open_run(target)
        frames = stored.frames(state)
        picks = range(len(stored.names)) if name is None else [stored.object_index(name)]
        return [(stored.load_object(i), frames[:, stored.ranges[i].start:stored.ranges[i].stop]) for i in picks]
    if name is not None and (state is None or not state.is_dir()):
        raise FrepdInputError("--object picks an object of a run directory: give the run directory (as the "
                              "target or as --state), or leave --object out")
    obj, _, _ = load_frep(target)
    if state is None:
        return [(obj, None)]
    if not state.is_dir():
        return [(obj, load_states(state, len(obj.vertices)))]
    stored = open_run(state)
    part = stored.ranges[_one_object(state, name)]
    if len(part) != len(obj.vertices):
        raise FrepdInputError(f"the run's object in '{state}' has {len(part)} vertices, the object "
                              f"{len(obj.vertices)}; give the run's own object or choose another with --object NAME")
    return [(obj, stored.frames()[:, part.start:part.stop])]


OBJECT_OPTION = typer.Option(None, "--object", help="The object of a run to draw or export alone (its name in "
                                                    "the scene; default: every object of the run).")


def _check_frame(frame: int, count: int) -> None:
    if not -count <= frame < count:
        raise FrepdInputError(f"--frame {frame} is outside the {count} frame(s); give 0 to {count - 1}, or -1 for "
                              "the last")


@app.command("export")
def export_cmd(
    target: Path = typer.Argument(..., help="OBJECT.frep or a run directory."),
    output: Path = typer.Option(..., "-o", "--output", help="OUT.obj, .ply, .glb, .gltf, .usd, .usda or .usdc."),
    state: Path | None = typer.Option(None, help="State file (.npz with q or frames) or run directory."),
    level: int = typer.Option(4, help="Tessellation level L (L² triangles per patch), 1 to 64."),
    frame: int = typer.Option(-1, help="Frame to export to OBJ/PLY/glTF (default: the last)."),
    object_name: str | None = OBJECT_OPTION,
) -> None:
    """Tessellate the (deformed) free-form surface and write it; USD gets every frame, time-sampled.
    A run directory gives all its objects in one mesh, as its scene.usda holds them."""
    from frepd.geometry.field import PatchField
    from frepd.geometry.tessellate import Tessellator
    from frepd.io.atomic import check_output_path
    from frepd.io.export import MESH_SUFFIXES, USD_SUFFIXES, write_mesh, write_usd_animation
    from frepd.render.pictures import merge

    def action():
        check_output_path(output, MESH_SUFFIXES + USD_SUFFIXES)
        resolve_device("cpu")  # quiet Warp: tessellation runs on the CPU in float64
        parts = _objects_and_states(target, state, object_name)
        count = 1 if parts[0][1] is None else len(parts[0][1])
        usd = output.suffix.lower() in USD_SUFFIXES
        if not usd:
            _check_frame(frame, count)
        tessellators = [Tessellator(PatchField(obj, "cpu", "float64"), level) for obj, _ in parts]

        def mesh(k: int):
            return merge([t.mesh(None if frames is None else frames[k])
                          for t, (_, frames) in zip(tessellators, parts, strict=True)])
        if usd:
            meshes = [mesh(k) for k in range(count)]
            write_usd_animation(output, [m[0] for m in meshes], meshes[0][1], [m[2] for m in meshes])
        else:
            V, F, N = mesh(frame % count)
            write_mesh(output, V, F, N)
        triangles = sum(len(t.faces) for t in tessellators)
        console.print(f"wrote {output}: {triangles} triangles × {count if usd else 1} frame(s)")

    guard(action)


@dataclass(frozen=True)
class _RenderOptions:
    """How ``frepd render`` draws, as given on the command line (None: the run's, or the default)."""

    width: int | None
    height: int | None
    camera: Camera | None
    ground: float | str | None  # "auto", None (no ground) or a height (m)
    supersample: int
    mesh_level: int | None
    device: str


def _ground_option(text: str) -> float | str | None:
    """``--ground``: "auto", None for "none", or a height (m)."""
    import math

    word = text.strip().lower()
    if word in ("auto", "none"):
        return "auto" if word == "auto" else None
    try:
        height = float(word)
    except ValueError:
        height = math.nan
    if not math.isfinite(height):
        raise FrepdInputError(f"--ground {text!r}: give auto, none or the height of the ground plane in metres "
                              "(e.g. --ground -0.05)")
    return height


def _frames_drawn(count: int, frame: int | None, video: bool) -> list[int]:
    """Indices of the frames a picture (``frame``, default the last) or a video (all) draws."""
    if video:
        if frame is not None:
            raise FrepdInputError("--frame picks the frame of a picture; a video draws every frame, so leave it out")
        return list(range(count))
    frame = -1 if frame is None else frame
    _check_frame(frame, count)
    return [frame % count]


def _run_pictures(run: Path, state: Path | None, name: str | None, look: _RenderOptions, frame: int | None,
                  video: bool):
    """The pictures of run directory ``run`` as the run drew them (unless ``look`` overrides):
    (Pictures, [(positions, time s)] to draw, the run's fps)."""
    from frepd.render.pictures import Pictures, PictureSettings
    from frepd.scene.build import ground_height
    from frepd.scene.drawing import scene_camera, scene_tools
    from frepd.scene.handles import scene_handles
    from frepd.scene.stored import open_run

    stored = open_run(run)
    picks = range(len(stored.names)) if name is None else [stored.object_index(name)]
    scene = stored.scene()
    frames = stored.frames(state)
    drawn = _frames_drawn(len(frames), frame, video)
    objects = [stored.load_object(i) for i in range(len(stored.names))]
    own_ground = ground_height(scene.colliders)
    camera = look.camera or scene_camera(scene, objects, scene_handles(scene, objects), own_ground)
    r, fps = scene.render, scene.simulation.fps
    settings = PictureSettings(look.width or r.width, look.height or r.height,
                               "exact" if look.mesh_level is None and r.mode == "exact" else "mesh",
                               look.mesh_level or r.level, look.supersample,
                               own_ground if look.ground == "auto" else look.ground)
    pictures = Pictures([objects[i] for i in picks], [stored.ranges[i] for i in picks], camera, settings,
                        scene_tools(scene.colliders), look.device)
    return pictures, [(frames[k], k / fps) for k in drawn], fps


def _object_pictures(target: Path, state: Path | None, name: str | None, look: _RenderOptions, frame: int | None,
                     video: bool):
    """The pictures of the object ``target`` (a .frep) at its rest shape or ``state``'s frames,
    framed on it, over a ground plane below its lowest reach: as :func:`_run_pictures`."""
    from frepd.render.framing import lowest_reach
    from frepd.render.pictures import Pictures, PictureSettings

    [(obj, frames)] = _objects_and_states(target, state, name)
    positions = [obj.vertices] if frames is None else list(frames)
    drawn = [positions[k] for k in _frames_drawn(len(positions), frame, video)]
    ground = look.ground
    if ground == "auto":  # under the dents too, which reach below the vertices
        size = float(np.linalg.norm(np.ptp(obj.vertices, axis=0)))
        ground = lowest_reach(obj, drawn, look.device) - 1e-4 * size
    settings = PictureSettings(look.width or 640, look.height or 480, "exact" if look.mesh_level is None else "mesh",
                               look.mesh_level or 3, look.supersample, ground)
    pictures = Pictures([obj], [range(len(obj.vertices))], look.camera, settings, [], look.device)
    return pictures, [(q, 0.0) for q in drawn], None


@app.command()
def render(
    target: Path = typer.Argument(..., help="OBJECT.frep or a run directory."),
    output: Path = typer.Option(..., "-o", "--output", help="OUT.png, .mp4 or .gif."),
    width: int | None = typer.Option(None, help="Image width in pixels (default: the run's, else 640)."),
    height: int | None = typer.Option(None, help="Image height in pixels (default: the run's, else 480)."),
    camera: str | None = typer.Option(None, help="'ex,ey,ez:tx,ty,tz[:fov]'; default: the run's camera, or framed "
                                                 "on the object."),
    state: Path | None = typer.Option(None, help="State file or run directory (positions to render)."),
    frame: int | None = typer.Option(None, help="Frame to draw into a PNG (default: the last; -1 is the last)."),
    ground: str = typer.Option("auto", help="Ground plane: auto (the run's; under an object, below the lowest "
                                            "reach of its surface), none, or a height in metres."),
    supersample: int = typer.Option(DEFAULT_SUPERSAMPLE, help=f"Rays per pixel side for anti-aliasing, 1 (off) to "
                                                             f"{MAX_SUPERSAMPLE}."),
    device: str = typer.Option("auto", help="cpu, cuda or auto."),
    mesh_level: int | None = typer.Option(None, help="Ray cast the level-L tessellation instead of the exact surface."),
    fps: float | None = typer.Option(None, help="Video frame rate (default: the run's, else 30; MP4 up to 240, GIF "
                                                "up to 50)."),
    object_name: str | None = OBJECT_OPTION,
) -> None:
    """Ray cast the free-form surface (exactly, or its tessellation) to an image or a video. A run
    directory is drawn as the run drew it: its objects, colliders, ground plane, camera and image
    size, unless an option overrides one."""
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

    def action():
        check_output_path(output, IMAGE_SUFFIXES + VIDEO_SUFFIXES)
        video = output.suffix.lower() in VIDEO_SUFFIXES
        if video and fps is not None:
            check_fps(fps, output.suffix.lower())
        check_image_size(1 if width is None else width, 1 if height is None else height)
        if not 1 <= supersample <= MAX_SUPERSAMPLE:
            raise FrepdInputError(f"--supersample {supersample}: give the rays per pixel side as a whole number "
                                  f"from 1 (no anti-aliasing) to {MAX_SUPERSAMPLE}")
        where = resolve_device(device if device == "auto" else check_device(device))
        look = _RenderOptions(width, height, Camera.parse(camera) if camera else None, _ground_option(ground),
                              supersample, mesh_level, where)
        make = _run_pictures if target.is_dir() else _object_pictures
        pictures, drawn, own_fps = make(target, state, object_name, look, frame, video)
        if video:
            with VideoWriter(output, check_fps(fps or own_fps or 30.0, output.suffix.lower())) as writer:
                for q, t in drawn:
                    writer.append(pictures.render(q, t))
        else:
            write_image(output, pictures.render(*drawn[0]))
        console.print(f"wrote {output} ({len(drawn)} frame(s), {pictures.last_ms:.1f} ms for the last)")

    guard(action)
