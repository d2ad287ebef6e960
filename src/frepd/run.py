"""Simulation runs of free-form patch objects: simulate, render every frame, and write the
video, snapshot images, per-frame statistics (as they go) and the states of a run directory.

A run directory holds ``object.frep``, ``states.npz`` (``frames`` F×N×3, m), ``stats.jsonl``
(one line per frame), ``stats.json`` (summary), ``video.mp4`` and ``images/frame_XXXX.png``."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from frepd.geometry.field import PatchField
from frepd.geometry.generate import object_from_mesh, random_perturbations
from frepd.geometry.patches import PatchObject
from frepd.io.frep_format import save_frep
from frepd.physics.builder import ModelBuilder
from frepd.physics.materials import Material
from frepd.render.camera import Camera
from frepd.render.output import VideoWriter, write_image
from frepd.render.renderer import PatchRenderer
from frepd.solvers.pd import PDSolver


@dataclass
class RunSettings:
    """frames at ``fps`` (each ``substeps`` PD steps), image size (pixels), solver choice."""

    frames: int = 90
    fps: float = 30.0
    substeps: int = 2
    width: int = 480
    height: int = 360
    device: str = "cpu"
    precision: str = "float32"
    method: str = "chebyshev"
    iterations: int = 64
    snapshots: int = 4


def bundled(name: str) -> Path:
    return Path(str(resources.files("frepd") / "data" / name))


def default_object(seed: int = 7) -> PatchObject:
    """The demo's object: spot (bundled, CC0) as a solid, 0.8 m long, one bump or dent per patch,
    tilted by 10° and lifted 0.1 m above the ground."""
    obj = object_from_mesh(bundled("spot_tets.vtk"), "solid")
    V = obj.vertices
    lo, hi = V.min(axis=0), V.max(axis=0)
    V = (V - 0.5 * (lo + hi)) * (0.8 / (hi - lo).max())
    angle = np.radians(10.0)
    c, s = np.cos(angle), np.sin(angle)
    V = V @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T
    V[:, 1] += 0.1 - V[:, 1].min()
    obj.vertices = V
    obj.perturbations = random_perturbations(obj, per_patch=1, amplitude=0.6, seed=seed)
    obj.name = "spot"
    return obj


DEFAULT_MATERIAL = Material(youngs_modulus=1e5, poisson_ratio=0.3, density=1000.0)


def simulate(obj: PatchObject, material: Material, out_dir: str | Path, settings: RunSettings,
             ground: float = 0.0, camera: Camera | None = None, progress=None) -> dict:
    """Drop ``obj`` on a ground plane at height ``ground`` (m) and write a run directory."""
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    save_frep(obj, out / "object.frep", material={k: v for k, v in vars(material).items() if v is not None})
    builder = ModelBuilder(gravity=(0.0, -9.81, 0.0), damping=0.5)
    obj.add_to(builder, material)
    builder.add_ground(ground, friction=0.6)
    model = builder.finalize(device=settings.device, precision=settings.precision)
    solver = PDSolver(model, settings.method, iterations=settings.iterations)
    field = PatchField(obj, settings.device, settings.precision)
    renderer = PatchRenderer([field], ground=ground)
    if camera is None:
        lo, hi = renderer.bounds()
        center, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        lo, hi = center - 1.3 * half, center + 1.3 * half  # room for the object to settle
        lo[1] = ground
        camera = Camera.framing(lo, hi, direction=(-0.7, 0.5, -1.0))
    dt = 1.0 / (settings.fps * settings.substeps)
    state, spare, control = model.state(), model.state(), model.control()
    snapshot_frames = set(np.linspace(0, settings.frames - 1, settings.snapshots).round().astype(int).tolist())
    frames, sim_ms, render_ms = [], [], []
    with VideoWriter(out / "video.mp4", settings.fps) as video, open(out / "stats.jsonl", "w") as log:
        for frame in range(settings.frames):
            t0 = time.perf_counter()
            step_stats = []
            if frame > 0:
                for _ in range(settings.substeps):
                    step_stats.append(solver.step(state, spare, control, dt))
                    state, spare = spare, state
            sim_ms.append(1e3 * (time.perf_counter() - t0))
            q = state.q.numpy().astype(np.float64)
            field.update_frames(state.q)
            image, _ = renderer.render(settings.width, settings.height, camera)
            render_ms.append(renderer.last_ms)
            video.append(image)
            if frame in snapshot_frames:
                write_image(out / "images" / f"frame_{frame:04d}.png", image)
            frames.append(q)
            record = {"frame": frame, "time": frame / settings.fps, "sim_ms": sim_ms[-1], "render_ms": render_ms[-1],
                      "steps": [s.to_dict() for s in step_stats]}
            log.write(json.dumps(record) + "\n")
            log.flush()
            if progress:
                progress(frame + 1, settings.frames)
    np.savez_compressed(out / "states.npz", frames=np.stack(frames), fps=settings.fps)
    summary = {
        "object": obj.name, "kind": obj.kind, "vertices": int(len(obj.vertices)),
        "tets": int(0 if obj.tets is None else len(obj.tets)), "patches": obj.patch_count,
        "perturbations": obj.perturbation_count, "device": str(model.device), "precision": settings.precision,
        "method": settings.method, "iterations": settings.iterations, "frames": settings.frames,
        "fps": settings.fps, "substeps": settings.substeps, "image": [settings.width, settings.height],
        "rho": solver.parameters(dt)[0], "gamma": solver.parameters(dt)[1],
        "mean_sim_ms_per_frame": float(np.mean(sim_ms[1:])) if len(sim_ms) > 1 else 0.0,
        "mean_render_ms_per_frame": float(np.mean(render_ms)),
        "lowest_point_m": float(np.stack(frames)[:, :, 1].min()),
        "files": {"video": "video.mp4", "images": sorted(p.name for p in (out / "images").glob("*.png")),
                  "states": "states.npz", "stats": "stats.jsonl", "object": "object.frep"},
    }
    (out / "stats.json").write_text(json.dumps(summary, indent=1))
    return summary
