"""Runs of a scene: simulate, render and write the run directory as it goes, with checkpoints
that a later run resumes from bit for bit.

A run directory (docs/scenes.md) holds ``scene.json`` (the validated scene), ``objects/NAME.frep``,
``stats.jsonl`` (one line per frame), ``states.npz`` (``frames`` F×N×3 positions in m, every
particle of every object; ``object_ranges`` K×2; ``fps``), ``video.mp4``, optional
``frames/frame_XXXX.png`` (every N-th frame and the last), ``meshes/``, ``scene.usda``,
``checkpoints/frame_XXXX.npz`` and, at the end, ``summary.json`` with ``status`` "finished",
"failed" or "interrupted". Every file is written to a temporary name and renamed, so each one is
complete or absent."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from importlib import resources
from pathlib import Path

import numpy as np

from frepd.errors import FrepdInputError
from frepd.io.atomic import atomic_path, check_output_path, write_json_atomic, write_text_atomic
from frepd.precision import resolve_device
from frepd.render.pictures import Pictures, merge
from frepd.scene.drawing import scene_pictures
from frepd.scene.schema import Scene
from frepd.scene.sim import SceneSim, StepFailed

CHECKPOINTS = "checkpoints"


def bundled(name: str) -> Path:
    """A file bundled with frepd (``frepd/data/NAME``)."""
    return Path(str(resources.files("frepd") / "data" / name))


def fingerprint(scene: Scene | dict) -> str:
    """The scene (or its ``model_dump(mode="json")``, as scene.json holds it) as JSON without the
    keys a resumed run may change (frame count, device)."""
    data = json.loads(json.dumps(scene if isinstance(scene, dict) else scene.model_dump(mode="json")))
    data["simulation"].pop("frames")
    data["simulation"].pop("device")
    data.pop("description")
    return json.dumps(data, sort_keys=True)


def inverted_elements(model, q: np.ndarray) -> int:
    """Tetrahedra of the model with negative volume at positions ``q`` (N×3)."""
    if len(model.tets) == 0:
        return 0
    x = q[model.tets]
    det = np.linalg.det(np.stack([x[:, k] - x[:, 0] for k in (1, 2, 3)], axis=2))
    return int(np.count_nonzero(det < 0))


# -- the run ------------------------------------------------------------------------------
def _latest_checkpoint(out: Path) -> Path | None:
    found = sorted((out / CHECKPOINTS).glob("frame_*.npz")) if (out / CHECKPOINTS).is_dir() else []
    return found[-1] if found else None


def _resume_point(out: Path, scene: Scene) -> Path | None:
    """The checkpoint ``--resume`` continues from (None: the run starts from its first frame),
    once ``out`` is known to be empty or to hold a run of this scene; changes nothing."""
    if not out.exists() or not any(out.iterdir()):
        return None
    try:
        stored = json.loads((out / "scene.json").read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FrepdInputError(f"--resume: {out} holds no frepd run (no scene.json), so there is nothing to "
                              "continue; choose an empty folder") from None
    except (OSError, ValueError):
        raise FrepdInputError(f"--resume: {out}/scene.json cannot be read; replace that run with --overwrite "
                              "or run into a new folder") from None
    try:
        same = fingerprint(stored) == fingerprint(scene)
    except (KeyError, TypeError, AttributeError):  # not a scene frepd wrote
        same = False
    if not same:
        raise _different_scene(out)
    return _latest_checkpoint(out)


def _different_scene(out: Path) -> FrepdInputError:
    return FrepdInputError(f"--resume: {out} was run with a different scene; run into a new folder or give the "
                           "scene it was made with")


def _remove_leftovers(out: Path) -> None:
    """Temporary files of a run that was killed while writing (they never became real files)."""
    for tmp in out.rglob(".*.part*"):
        tmp.unlink(missing_ok=True)


def _remove_run(out: Path) -> None:
    """The files and folders an earlier run wrote into ``out`` (nothing else)."""
    import shutil

    for name in ("scene.json", "stats.jsonl", "summary.json", "states.npz", "video.mp4", "scene.usda"):
        (out / name).unlink(missing_ok=True)
    for folder in (CHECKPOINTS, "frames", "meshes", "objects"):
        if (out / folder).is_dir():
            shutil.rmtree(out / folder)


def frame_contact(stats: list) -> dict | None:
    """A frame's contact between surfaces from its steps' StepStats (None without it): the last
    step's ``pairs``, the smallest ``min_clearance`` (m), and the steps' ``bound_hits``,
    ``overflows``, ``detections`` and ``refreshes`` summed."""
    steps = [s.contact for s in stats if s.contact is not None]
    if not steps:
        return None
    return {"pairs": steps[-1]["pairs"], "min_clearance": min(c["min_clearance"] for c in steps),
            **{key: sum(c[key] for c in steps) for key in ("bound_hits", "overflows", "detections", "refreshes")}}


class RunDirectory:
    """One run directory being written: the frames recorded so far, their stats, pictures,
    meshes and checkpoints, and the summary at the end."""

    def __init__(self, scene: Scene, out: Path, sim: SceneSim, total: int):
        self.scene, self.out, self.sim, self.total = scene, out, sim, total
        self.output = scene.output
        self.history: list[np.ndarray] = []
        self.lines: list[str] = []
        self.sim_ms: list[float] = []
        self.render_ms: list[float] = []
        self.iterations: list[int] = []
        self.gradient_ratios: list[float] = []
        self.unconverged = 0
        self.at_floor = 0
        self.last_stats = None
        self.pictures = self._pictures() if self.output.video or self.output.frames else None
        self.video = None
        self.resumed_from = None

    def write_static(self) -> None:
        """Write what does not change during the run: scene.json and every object's .frep file."""
        from frepd.io.frep_format import save_frep

        write_json_atomic(self.out / "scene.json", self.scene.model_dump(mode="json"))
        for spec, obj in zip(self.scene.objects, self.sim.objects, strict=True):
            with atomic_path(self.out / "objects" / f"{obj.name}.frep") as tmp:
                save_frep(obj, tmp, material=spec.material.model_dump(exclude_none=True))

    def resume(self, checkpoint: Path) -> None:
        """Continue from ``checkpoint`` (.npz): the simulator's state, the stored frames and the stats
        lines up to it; a checkpoint of another scene is refused (FrepdInputError)."""
        with np.load(checkpoint) as data:
            if str(data["fingerprint"]) != fingerprint(self.scene):
                raise _different_scene(self.out)
            self.sim.restore(data)
            self.history = list(data["history"])
        lines = (self.out / "stats.jsonl").read_text().splitlines() if (self.out / "stats.jsonl").exists() else []
        self.lines = lines[: len(self.history)]
        self.resumed_from = len(self.history) - 1

    def open_video(self) -> None:
        """Start video.mp4 (a temporary file until :meth:`close_video`); a resumed run draws its
        first frames again from the stored positions."""
        from frepd.render.output import VideoWriter

        if not self.output.video:
            return
        self.video = VideoWriter(self.out / "video.mp4", self.scene.simulation.fps)
        for frame, q in enumerate(self.history):
            if frame % self.scene.render.every == 0:
                self.video.append(self.pictures.render(q, frame / self.sim.fps))

    def close_video(self) -> None:
        """Finish video.mp4 (its writer renames the temporary file into place)."""
        if self.video is not None:
            self.video.close()  # the writer renames its temporary file into place
            self.video = None

    def record(self, stats: list, sim_ms: float) -> None:
        """Store, log and draw the simulator's current frame."""
        sim, frame = self.sim, self.sim.frame
        q = sim.positions()
        render_ms = None
        if self.pictures is not None:
            draw_video = self.video is not None and frame % self.scene.render.every == 0
            draw_png = self.output.frames and (frame % self.output.frames == 0 or frame == self.total - 1)
            if draw_video or draw_png:
                image = self.pictures.render(q, sim.time)
                render_ms = self.pictures.last_ms
                if draw_video:
                    self.video.append(image)
                if draw_png:
                    from frepd.render.output import write_image

                    with atomic_path(self.out / "frames" / f"frame_{frame:04d}.png") as tmp:
                        write_image(tmp, image)
        meshes = self.output.meshes
        if meshes is not None and frame % meshes.every == 0:
            self._write_meshes(q, frame, meshes)
        if stats:
            self.sim_ms.append(sim_ms)
            self.iterations += [s.iterations for s in stats]
            self.gradient_ratios += [s.gradient_ratio for s in stats]
            self.unconverged += sum(not s.converged for s in stats)
            self.at_floor += sum(not s.converged and "rounding floor" in (s.reason or "") for s in stats)
            self.last_stats = stats[-1]
        if render_ms is not None:
            self.render_ms.append(render_ms)
        record = {"frame": frame, "time": sim.time, "sim_ms": sim_ms, "render_ms": render_ms,
                  "contact": frame_contact(stats), "steps": [s.to_dict() for s in stats]}
        self.lines.append(json.dumps(record, separators=(",", ":")))
        self.history.append(q)
        self.write_stats()
        every = self.output.checkpoint_every
        if every and frame > 0 and frame % every == 0:
            self.checkpoint()

    def write_stats(self) -> None:
        """Write stats.jsonl, one JSON line per frame so far (atomically)."""
        write_text_atomic(self.out / "stats.jsonl", "\n".join(self.lines) + "\n")

    def _write_meshes(self, q, frame: int, meshes) -> None:
        from frepd.io.export import write_mesh

        for obj, (V, F, N) in zip(self.sim.objects, self.pictures_or_fields().surfaces(q, meshes.level), strict=True):
            with atomic_path(self.out / "meshes" / f"frame_{frame:04d}_{obj.name}.{meshes.format}") as tmp:
                write_mesh(tmp, V, F, N)

    def _pictures(self) -> Pictures:
        sim = self.sim
        return scene_pictures(self.scene, sim.objects, sim.object_ranges, sim.camera, sim.ground, str(sim.model.device))

    def pictures_or_fields(self) -> Pictures:
        """The run's picture maker (its renderer and surfaces), made on first use."""
        if self.pictures is None:
            self.pictures = self._pictures()
        return self.pictures

    def write_states(self) -> None:
        """Write states.npz: every frame's positions (frames×N×3, m), fps and the objects' ranges and names."""
        ranges = np.asarray([[r.start, r.stop] for r in self.sim.object_ranges], dtype=np.int64)
        with atomic_path(self.out / "states.npz") as tmp:
            np.savez_compressed(tmp, frames=np.stack(self.history), fps=self.sim.fps, object_ranges=ranges,
                                object_names=np.asarray([o.name for o in self.sim.objects]))

    def checkpoint(self) -> None:
        """Write checkpoints/frame_XXXX.npz (and states.npz), then drop the older checkpoints."""
        path = self.out / CHECKPOINTS / f"frame_{self.sim.frame:04d}.npz"
        with atomic_path(path) as tmp:
            np.savez(tmp, history=np.stack(self.history), fingerprint=np.asarray(fingerprint(self.scene)),
                     **self.sim.checkpoint())
        self.write_states()
        for old in (self.out / CHECKPOINTS).glob("frame_*.npz"):
            if old != path:
                old.unlink()

    def write_usd(self) -> None:
        """Write scene.usda: the tessellated surfaces of every frame, time-sampled."""
        from frepd.io.export import write_usd_animation

        level = self.output.usd_level
        frames, normals, faces = [], [], None
        for q in self.history:
            V, faces, N = merge(self.pictures_or_fields().surfaces(q, level))
            frames.append(V)
            normals.append(N)
        with atomic_path(self.out / "scene.usda") as tmp:
            tmp.unlink()  # USD creates the layer itself
            write_usd_animation(tmp, frames, faces, normals, fps=self.sim.fps)

    def finish(self, status: str, reason: str | None) -> dict:
        """Close the video, write the stats, states, USD and summary.json; returns the summary."""
        self.close_video()
        self.write_stats()
        if self.history:
            self.write_states()
            if self.output.usd:
                self.write_usd()
        summary = self.summary(status, reason)
        write_json_atomic(self.out / "summary.json", summary, indent=1)
        return summary

    def summary(self, status: str, reason: str | None) -> dict:
        """The run's summary.json document for ``status`` (finished, failed, interrupted) and ``reason``."""
        sim, q = self.sim, self.history[-1]
        s = self.scene
        files = {"scene": "scene.json", "objects": [f"objects/{o.name}.frep" for o in sim.objects],
                 "stats": "stats.jsonl", "states": "states.npz"}
        if self.output.video:
            files["video"] = "video.mp4"
        if self.output.usd:
            files["usd"] = "scene.usda"
        return {
            "status": status, "reason": reason, "scene": str(s.path) if s.path else None,
            "frames": len(self.history), "frames_requested": self.total, "resumed_from": self.resumed_from,
            "objects": [{"name": o.name, "kind": o.kind, "vertices": int(len(o.vertices)),
                         "tets": int(0 if o.tets is None else len(o.tets)), "patches": o.patch_count,
                         "perturbations": o.perturbation_count} for o in sim.objects],
            "device": str(sim.model.device), "precision": s.simulation.precision, "method": s.solver.method,
            "iterations": s.solver.iterations, "tolerance": sim.solver.options.tolerance,
            "max_iterations": sim.solver.options.iteration_limit, "rho": sim.parameters[0] if sim.parameters else None,
            "gamma": sim.parameters[1] if sim.parameters else None, "fps": sim.fps, "substeps": sim.substeps,
            "dt": sim.dt, "image": [s.render.width, s.render.height],
            "mean_sim_ms_per_frame": float(np.mean(self.sim_ms)) if self.sim_ms else 0.0,
            "mean_render_ms_per_frame": float(np.mean(self.render_ms)) if self.render_ms else 0.0,
            "mean_iterations": float(np.mean(self.iterations)) if self.iterations else 0.0,
            # steps whose gradient did not reach the tolerance (1e-2 without one) of its scale,
            # max(‖∇ε₀‖, weight): the object's stiffness may differ from its material's; of them, those
            # that ended at the rounding floor of the precision (StepStats.reason)
            "unconverged_steps": self.unconverged,
            "unconverged_at_floor": self.at_floor,
            "max_gradient_ratio": float(max(self.gradient_ratios)) if self.gradient_ratios else None,
            "final_energy": None if self.last_stats is None else float(self.last_stats.objective),
            "lowest_point_m": float(q[:, 1].min()),
            "inverted_elements": inverted_elements(sim.model, q),
            "files": files,
        }


def run_scene(scene: Scene, out_dir: str | Path, *, frames: int | None = None, device: str | None = None,
              resume: bool = False, progress: Callable[[int, int], None] | None = None,
              status: Callable[[str], None] | None = None, overwrite: bool = False) -> dict:
    """Simulate ``scene`` for ``frames`` frames (default: the scene's, the initial state
    included) on ``device`` (default: the scene's; "auto" picks CUDA when present) and write the
    run directory ``out_dir`` as it goes. ``resume`` continues from its last checkpoint (from the
    first frame where it has none; a folder holding another scene's run, or no run, is refused);
    ``overwrite`` replaces an earlier run there (only a folder with a run's scene.json).

    ``progress(done, total)`` is called after each frame, ``status(text)`` with a line to show
    while something slow runs (""= done). Returns the summary (also in summary.json): its
    ``status`` is "finished", "failed" (a solver step failed; ``reason`` says where and why) or
    "interrupted" (Ctrl-C); the directory is consistent in every case."""
    out = check_output_path(out_dir, option="--out", directory=True)
    total = scene.simulation.frames if frames is None else int(frames)
    if total < 1:
        raise FrepdInputError(f"--frames must be at least 1, got {total}")
    checkpoint = _resume_point(out, scene) if resume else None
    if not resume and out.exists() and any(out.iterdir()):
        if not overwrite:
            raise FrepdInputError(f"--out {out} already holds files; continue that run with --resume, replace it "
                                  "with --overwrite or choose an empty folder")
        if not (out / "scene.json").is_file():
            raise FrepdInputError(f"--overwrite: {out} holds no frepd run (no scene.json), so nothing is replaced; "
                                  "choose an empty folder")
    device_name = resolve_device(device or scene.simulation.device)  # refused before anything is built
    say = status or (lambda text: None)
    say("building the scene")
    sim = SceneSim(scene, device_name)
    run = RunDirectory(scene, out, sim, total)
    if checkpoint is not None:
        run.resume(checkpoint)  # before any file changes: a refused resume leaves the run as it was
    if overwrite and not resume:
        _remove_run(out)
    out.mkdir(parents=True, exist_ok=True)
    _remove_leftovers(out)
    (out / "summary.json").unlink(missing_ok=True)
    run.write_static()
    state, reason = "finished", None
    try:
        run.open_video()
        if not run.history:
            run.record([], 0.0)
        if progress:
            progress(len(run.history), total)
        say("tuning the solver's ρ and γ (once per run)")
        sim.tune()
        say("")
        while len(run.history) < total:
            start = time.perf_counter()
            try:
                stats = sim.step_frame()
            except StepFailed as exc:
                state, reason = "failed", str(exc)
                break
            run.record(stats, 1e3 * (time.perf_counter() - start))
            if progress:
                progress(len(run.history), total)
    except KeyboardInterrupt:
        state, reason = "interrupted", f"interrupted by the user after frame {len(run.history) - 1}"
    except Exception as exc:  # a bug: still leave a consistent directory that says what happened
        run.finish("failed", f"{type(exc).__name__}: {exc}")
        raise
    summary = run.finish(state, reason)
    return summary
