"""``frepd bench render``: tessellation and ray-casting times of a free-form object.

The object is deformed by a smooth bend (its base vertices displaced by a sine wave), as in a
simulated frame; every timing is the median of ``repeats`` runs after one warm-up."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from frepd.bench import machine_description
from frepd.geometry.field import PatchField
from frepd.geometry.tessellate import Tessellator
from frepd.io.frep_format import load_frep
from frepd.render.camera import Camera
from frepd.render.renderer import MeshRenderer, PatchRenderer


def bend(vertices: np.ndarray) -> np.ndarray:
    """A smooth deformation: a sine-wave bend of amplitude 15 % of the object's size."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    size = float((hi - lo).max())
    u = (vertices - lo) / size
    q = vertices.copy()
    q[:, 1] += 0.15 * size * np.sin(2.0 * np.pi * u[:, 0]) * np.cos(np.pi * u[:, 2])
    return q


def _median_ms(action, repeats: int) -> float:
    action()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        action()
        times.append(1e3 * (time.perf_counter() - t0))
    return float(np.median(times))


def run_render_bench(path: str | Path, sizes=((640, 480), (1280, 720)), level: int = 8, device: str = "cpu",
                     repeats: int = 3, image_dir: str | Path | None = None, supersample: int = 1) -> dict:
    """Times (ms) of tessellation at ``level`` and of exact and mesh renders at each size, with
    supersample × supersample rays per pixel (1: one ray per pixel)."""
    from frepd.render.output import write_image

    obj, _, _ = load_frep(path)
    field = PatchField(obj, device)
    field.update_frames(bend(obj.vertices))
    tess = Tessellator(field, level)
    tess_ms = _median_ms(lambda: tess.mesh(), repeats)
    V, F, N = tess.mesh()
    exact = PatchRenderer([field], ground=float(V[:, 1].min()) - 0.02)
    lo, hi = exact.bounds()
    camera = Camera.framing(lo, hi, direction=(0.4, 0.9, 0.8))
    mesh = MeshRenderer(V, F, N, device=device, ground=float(V[:, 1].min()) - 0.02)
    result = {"object": str(path), "patches": obj.patch_count, "perturbations": obj.perturbation_count,
              "device": str(field.device), "machine": machine_description(),
              "tessellation": {"level": level, "triangles": int(len(F)), "vertices": int(len(V)),
                               "ms": tess_ms}, "supersample": supersample, "renders": []}
    for width, height in sizes:
        entry = {"width": width, "height": height}
        for name, renderer in (("exact", exact), ("mesh", mesh)):
            entry[f"{name}_ms"] = _median_ms(
                lambda r=renderer, w=width, h=height: r.render(w, h, camera, supersample), repeats)
            if image_dir is not None:
                image, _ = renderer.render(width, height, camera, supersample)
                write_image(Path(image_dir) / f"{Path(path).stem}_{name}_{width}x{height}.png", image)
        result["renders"].append(entry)
    return result
