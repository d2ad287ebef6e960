"""The ``frepd`` command line: a thin layer over the library API."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from frepd.errors import FrepdInputError

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Projective Dynamics of free-form objects.")
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks: print numbers and write JSON.")
app.add_typer(bench_app, name="bench")
console = Console(width=None if Console().is_terminal else 140)
err_console = Console(stderr=True)


def resolve_device(device: str) -> str:
    """'auto' → 'cuda' when a CUDA device is present, else 'cpu'; other names are checked."""
    import warp as wp

    wp.config.quiet = True  # no start-up banner
    wp.config.log_level = wp.LOG_WARNING  # no per-module compile/load lines
    wp.init()
    if device == "auto":
        return "cuda" if wp.is_cuda_available() else "cpu"
    try:
        wp.get_device(device)
    except Exception:
        raise FrepdInputError(f"device '{device}' is not available here; use cpu, cuda or auto") from None
    return device


def fail(message: str) -> None:
    err_console.print(f"[bold red]error:[/] {message}", soft_wrap=True, highlight=False)
    raise typer.Exit(code=2)


def _floats(values: list[float], extra: list[str], option: str) -> list[float]:
    out = list(values)
    for token in extra:
        try:
            out.append(float(token))
        except ValueError:
            fail(f"unexpected argument '{token}' (after {option} give numbers only)")
    return out


@bench_app.command(
    "convergence",
    context_settings={"allow_extra_args": True, "ignore_unknown_options": False},
)
def bench_convergence(
    ctx: typer.Context,
    mesh: Path = typer.Option(..., help="Closed surface (tetrahedralized) or tet-mesh file, used as is."),
    stiffness: list[float] = typer.Option([1e4, 1e5, 1e6], help="Stiffness s in Pa (several values allowed)."),
    solvers: str = typer.Option("jacobi,chebyshev,direct,direct+chebyshev,cg", help="Comma-separated global steps."),
    iterations: int = typer.Option(400, min=2, help="Iterations of the one step."),
    device: str = typer.Option("cpu", help="cpu, cuda or auto."),
    precision: str = typer.Option("float32", help="float32 or float64."),
    sweep: bool = typer.Option(False, help="Also run Chebyshev with hand-picked ρ (best_hand_picked)."),
    quality: bool = typer.Option(False, help="TetGen quality refinement when tetrahedralizing a surface."),
    mesher: str = typer.Option("tetgen", help="tetgen (keeps boundary faces) or ftetwild (repairs, remeshes)."),
    json_path: Path = typer.Option(..., "--json", help="Where to write the JSON results."),
    plot: Path | None = typer.Option(None, help="Where to write a convergence plot (PNG)."),
) -> None:
    """The standard stretched-and-twisted one-step test (DESIGN §5)."""
    from frepd.bench.convergence import plot_convergence, run_convergence
    from frepd.solvers.pd import METHODS

    stiffnesses = _floats(stiffness, ctx.args, "--stiffness")
    names = [s.strip() for s in solvers.split(",") if s.strip()]
    unknown = [n for n in names if n not in METHODS]
    if unknown:
        fail(f"unknown solver '{unknown[0]}' in --solvers; choose from {', '.join(METHODS)}")
    if any(s <= 0 for s in stiffnesses):
        fail("--stiffness values must be positive (Pa)")
    try:
        dev = resolve_device(device)
        with console.status("benchmarking") as status:
            result = run_convergence(mesh, stiffnesses, names, iterations, dev, precision, sweep, quality,
                                     mesher, progress=lambda msg: status.update(msg))
    except FrepdInputError as exc:
        fail(str(exc))
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(result, indent=1))
    if plot is not None:
        plot_convergence(result, plot)
    table = Table(title=f"{mesh.name}: {result['vertices']} vertices, {result['tets']} tets, {result['device']}")
    for col in ("s (Pa)", "solver", "it→1e-2", "it→1e-3", "it→1e-4", "ms/it", "µs/tet/it", "ρ", "restarts"):
        table.add_column(col, justify="right")
    for case in result["cases"]:
        for name, run in case["solvers"].items():
            its = run["iterations_to"]
            counts = [str(its[t]) if its[t] is not None else "—" for t in its]
            table.add_row(f"{case['stiffness']:g}", escape(name), *counts,
                          f"{run['ms_per_iteration']:.3f}", f"{run['us_per_tet_iteration']:.3f}",
                          "" if run["rho"] is None else f"{run['rho']:.6f}", str(run["restarts"]))
        if "best_hand_picked" in case:
            b = case["best_hand_picked"]
            table.add_row(f"{case['stiffness']:g}", "best hand-picked ρ", *[str(b[t]) for t in b], "", "", "", "")
    console.print(table)
    console.print(f"wrote {json_path}" + (f" and {plot}" if plot else ""))


@bench_app.command("render")
def bench_render(
    obj: Path = typer.Option(..., "--object", help="OBJECT.frep (e.g. src/frepd/data/paper_test1.frep)."),
    sizes: str = typer.Option("640x480,1280x720", help="Comma-separated image sizes WxH."),
    level: int = typer.Option(8, help="Tessellation level for the mesh path and its timing."),
    device: str = typer.Option("cpu", help="cpu, cuda or auto."),
    repeats: int = typer.Option(3, min=1, help="Timed repeats (median reported)."),
    json_path: Path = typer.Option(..., "--json", help="Where to write the JSON results."),
    images: Path | None = typer.Option(None, help="Folder for the rendered pictures."),
) -> None:
    """Tessellation and exact / mesh ray-casting times of a deformed free-form object."""
    from frepd.bench.render import run_render_bench

    def action():
        try:
            parsed = [tuple(int(v) for v in s.lower().split("x")) for s in sizes.split(",")]
        except ValueError:
            raise FrepdInputError(f"--sizes must look like 640x480,1280x720, got {sizes!r}") from None
        result = run_render_bench(obj, parsed, level, resolve_device(device), repeats, images)
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(result, indent=1))
        t = result["tessellation"]
        console.print(f"{obj.name}: {result['patches']} patches, {result['perturbations']} perturbations, "
                      f"{result['device']}")
        console.print(f"tessellation L={t['level']}: {t['triangles']} triangles in {t['ms']:.1f} ms")
        for r in result["renders"]:
            console.print(f"{r['width']}×{r['height']}: exact {r['exact_ms']:.1f} ms, mesh {r['mesh_ms']:.1f} ms")

    _guard(action)


def _guard(action):
    """Run ``action``; a FrepdInputError becomes one red line and exit code 2."""
    try:
        return action()
    except FrepdInputError as exc:
        fail(str(exc))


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

    _guard(action)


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

    _guard(action)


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

    _guard(action)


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

    _guard(action)


def main() -> None:
    app()
