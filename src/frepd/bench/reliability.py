"""Reliability measurements: a long soak of a bundled scene, the hostile-input corpus, and killed
and resumed runs (:mod:`frepd.bench.reliability_page` writes the page that reports them)."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from frepd.bench import machine_description
from frepd.errors import FrepdInputError

DRIFT_LIMIT_M = 1e-3  # a resting object moves less than this over the soak
ENERGY_GROWTH_LIMIT = 0.01  # of M·|g|·(object height): the total energy never rises above its start by more
# "At rest": for REST_WINDOW_S no vertex moves more than REST_MOTION_M from where it was at the
# window's start (a rocking object passes through zero speed at each turn, so one quiet frame is not
# rest; a position test, not a speed test: in float32 a resting 1 MPa spot keeps a vibration of
# 0.2-1 mm/s rms, micrometres in amplitude, which the rms speed reports separately).
REST_MOTION_M = 1e-4
REST_WINDOW_S = 1.0


def mechanical_energy(masses: np.ndarray, gravity: np.ndarray, q: np.ndarray, v: np.ndarray) -> tuple[float, float]:
    """(kinetic, gravitational potential) energy in J of particles (masses kg, q m, v m/s);
    the potential is zero at the origin."""
    kinetic = 0.5 * float(np.sum(masses * np.einsum("ij,ij->i", v, v)))
    return kinetic, -float(np.sum(masses * (q @ gravity)))


@dataclass
class _SoakRecord:
    """What a soak records frame by frame (frame 0 is the start): the energies, the steps' iterations
    and failures, the positions at the settle frame, and the search for the rest frame (the first
    frame at or after the settle frame from which no vertex moves more than REST_MOTION_M for
    ``window`` frames)."""

    frames: int  # frames to run: the requested steps rounded up to whole frames
    settle_frame: int  # the frame of settle_s (at most ``frames``)
    window: int  # frames of REST_WINDOW_S
    masses: np.ndarray  # kg per particle
    gravity: np.ndarray  # m/s², float64
    mass_kg: float
    height_m: float  # the object's extent along gravity at the start
    energy_scale_j: float  # M·|g|·height: the energy of lifting it by its height
    energies: list[tuple[float, float]] = field(default_factory=list)  # (kinetic, potential) J per frame
    iterations: list[float] = field(default_factory=list)  # mean iterations per step, per stepped frame
    failed_steps: int = 0
    failure: str | None = None  # the StepFailed message that ended the soak
    first_nan_frame: int | None = None
    interrupted: bool = False  # ended by Ctrl-C
    settled_q: np.ndarray | None = None  # positions (m) at the settle frame
    quiet_since: tuple[int, np.ndarray] | None = None  # (frame, positions m) opening the current run of quiet frames
    rest_frame: int | None = None
    rest_q: np.ndarray | None = None  # positions (m) at the rest frame

    @classmethod
    def start(cls, sim, steps: int, settle_s: float) -> _SoakRecord:
        """An empty record for ``steps`` PD steps of ``sim`` (a SceneSim at its start), never at
        rest before ``settle_s`` seconds."""
        frames = math.ceil(steps / sim.substeps)
        masses, gravity = sim.model.masses, np.asarray(sim.model.gravity, dtype=np.float64)
        mass = float(masses.sum())
        g = float(np.linalg.norm(gravity))
        height = float(np.ptp(sim.positions() @ gravity)) / g if g > 0 else 0.0
        return cls(frames=frames, settle_frame=min(int(math.ceil(settle_s * sim.fps)), frames),
                   window=max(1, int(math.ceil(REST_WINDOW_S * sim.fps))), masses=masses, gravity=gravity,
                   mass_kg=mass, height_m=height, energy_scale_j=mass * max(g, 1.0) * max(height, 1e-3))

    def add_steps(self, stats: list) -> None:
        """Count one frame's step stats: their mean iterations and how many failed."""
        self.iterations.append(float(np.mean([s.iterations for s in stats])))
        self.failed_steps += sum(bool(getattr(s, "failed", False)) for s in stats)

    def add_frame(self, frame: int, q: np.ndarray, v: np.ndarray) -> None:
        """Record the finite state of ``frame`` (positions q m, velocities v m/s)."""
        self.energies.append(mechanical_energy(self.masses, self.gravity, q, v))
        if frame == self.settle_frame:
            self.settled_q = q
        if self.rest_frame is None and frame >= self.settle_frame:
            self._watch_for_rest(frame, q)

    def _watch_for_rest(self, frame: int, q: np.ndarray) -> None:
        # a vertex farther than REST_MOTION_M from the quiet run's start opens a new run
        if self.quiet_since is None or np.linalg.norm(q - self.quiet_since[1], axis=1).max() > REST_MOTION_M:
            self.quiet_since = (frame, q)
        elif frame - self.quiet_since[0] >= self.window:
            self.rest_frame, self.rest_q = self.quiet_since


def _run_soak_frames(sim, record: _SoakRecord, progress: Callable[[int, int], None] | None) -> None:
    """Step ``sim`` frame by frame into ``record`` until ``record.frames``, a failed step, a
    non-finite state or Ctrl-C (each noted in the record)."""
    from frepd.scene import StepFailed

    try:
        for frame in range(record.frames + 1):
            if frame > 0:
                try:
                    stats = sim.step_frame()
                except StepFailed as exc:
                    record.failure = str(exc)
                    return
                record.add_steps(stats)
            q, v = sim.state.positions(), sim.state.velocities()
            if not (np.isfinite(q).all() and np.isfinite(v).all()):
                record.first_nan_frame = frame
                return
            record.add_frame(frame, q, v)
            if progress is not None:
                progress(frame, record.frames)
    except KeyboardInterrupt:  # Ctrl-C: report the frames done so far
        record.interrupted = True


def _largest_displacement(q: np.ndarray, since: np.ndarray | None, finite: bool) -> float | None:
    """The largest vertex distance (m) between positions ``since`` and ``q``; None without
    ``since`` or when the soak ended non-finite."""
    return float(np.linalg.norm(q - since, axis=1).max()) if since is not None and finite else None


def _soak_result(sim, record: _SoakRecord, request: dict, wall_s: float) -> dict:
    """The soak's record (see :func:`soak`) from the frames in ``record``; ``request`` holds the
    scene, overrides, device and requested_steps, ``wall_s`` the seconds the frames took."""
    kinetic, potential = (list(column) for column in zip(*record.energies, strict=True))
    q = sim.state.positions()
    total = np.asarray(kinetic) + np.asarray(potential)
    done_frames = len(total) - 1
    done_steps = done_frames * sim.substeps
    finite = record.first_nan_frame is None
    moved = _largest_displacement(q, record.settled_q, finite)
    drift = _largest_displacement(q, record.rest_q, finite)
    rest = total[min(record.settle_frame, len(total) - 1):]
    speeds = (np.sqrt(2.0 * np.asarray(kinetic[record.rest_frame:]) / record.mass_kg)
              if record.rest_frame is not None else None)
    growth = float(max(total.max() - total[0], rest.max() - rest[0])) / record.energy_scale_j
    every = max(1, len(total) // 500)
    result = {
        "scene": request["scene"], "overrides": request["overrides"], "device": request["device"],
        "machine": machine_description(), "steps": done_steps,
        "requested_steps": request["requested_steps"], "substeps": sim.substeps, "dt": sim.dt, "fps": sim.fps,
        "particles": sim.model.particle_count, "settle_s": record.settle_frame / sim.fps,
        "wall_s": wall_s, "ms_per_step": 1e3 * wall_s / max(done_steps, 1),
        "mean_iterations": float(np.mean(record.iterations)) if record.iterations else None,
        "failed_steps": record.failed_steps, "failure": record.failure, "first_nan_frame": record.first_nan_frame,
        "interrupted": record.interrupted,
        "energy_start_j": float(total[0]), "energy_max_j": float(total.max()), "energy_end_j": float(total[-1]),
        "energy_scale_j": record.energy_scale_j, "height_m": record.height_m, "mass_kg": record.mass_kg,
        "energy_growth": growth, "kinetic_end_j": float(kinetic[-1]), "rest_motion_m": REST_MOTION_M,
        "rest_window_s": REST_WINDOW_S,
        "rms_speed_at_rest_m_s": None if speeds is None else [float(np.median(speeds)), float(speeds.max())],
        "rest_s": None if record.rest_frame is None else record.rest_frame / sim.fps, "drift_m": drift,
        "moved_after_settle_m": moved,
        "series": {"frame": list(range(0, len(total), every)), "kinetic_j": kinetic[::every],
                   "potential_j": potential[::every]},
    }
    result["passed"] = bool(finite and record.failure is None and not record.interrupted
                            and done_frames == record.frames and growth <= ENERGY_GROWTH_LIMIT
                            and drift is not None and drift < DRIFT_LIMIT_M)
    return result


def soak(scene_name: str = "spot-drop", steps: int = 10_000, overrides: dict | None = None, device: str = "cpu",
         settle_s: float = 5.0, progress: Callable[[int, int], None] | None = None) -> dict:
    """Run ``steps`` PD steps of a bundled scene (or .toml) with no input after the start and
    check it: every state finite, the mechanical energy never above its start, nor above its
    value at ``settle_s``, by more than ENERGY_GROWTH_LIMIT of M·|g|·height (``energy_growth``,
    the larger rise), and the object at rest does not drift: from the first frame at or after
    ``settle_s`` seconds from which no vertex moves more than REST_MOTION_M for REST_WINDOW_S
    (``rest_s``), the largest vertex displacement to the end (``drift_m``) is below DRIFT_LIMIT_M.
    ``moved_after_settle_m`` is the largest displacement from ``settle_s`` itself (settling
    included); ``rms_speed_at_rest_m_s`` the median and largest mass-weighted rms speed
    √(2·KE/M) from ``rest_s`` on (the vibration left at rest). Ctrl-C ends it early with the steps
    done so far (``interrupted``). ``overrides`` are dotted scene keys (as ``--set``), ``device`` a
    Warp device; ``progress(frame, frames)`` is called after every frame. Returns the record
    (per-frame series subsampled to at most 500 points)."""
    from frepd.scene import SceneSim, load_scene

    if steps < 1:
        raise FrepdInputError(f"--steps {steps}: give at least 1 step")
    sim = SceneSim(load_scene(scene_name, overrides), device)
    record = _SoakRecord.start(sim, steps, settle_s)
    t0 = time.perf_counter()
    _run_soak_frames(sim, record, progress)
    wall_s = time.perf_counter() - t0
    if not record.energies:
        raise FrepdInputError(f"the soak of {scene_name} stopped before its first frame; nothing to report")
    request = {"scene": scene_name, "overrides": overrides or {}, "device": device, "requested_steps": steps}
    return _soak_result(sim, record, request, wall_s)


def hostile_corpus(folder: str | Path) -> dict:
    """Load every file of a hostile-input corpus (``expected.toml`` beside the files, as in
    tests/data/hostile) and record what happened: refused with the expected cause, refused
    with another message, loaded, or an exception other than FrepdInputError."""
    from frepd.io.frep_format import load_frep
    from frepd.io.meshes import load_solid, load_surface, load_tet_mesh

    folder = Path(folder)
    manifest = folder / "expected.toml"
    if not manifest.is_file():
        raise FrepdInputError(f"--corpus {folder}: no expected.toml there; give the hostile-input folder "
                              "(tests/data/hostile)")
    loaders = {"surface": load_surface, "solid": load_solid, "tet": load_tet_mesh, "frep": load_frep}
    cases = []
    for case in tomllib.loads(manifest.read_text())["case"]:
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                loaders[case["as"]](folder / case["file"])
                outcome, message = "loaded", "; ".join(str(w.message) for w in caught) or None
            except FrepdInputError as exc:
                message = str(exc)
                outcome = "refused with its cause" if case.get("expect", "\0") in message else "refused, other cause"
            except Exception as exc:  # what the corpus exists to find
                outcome, message = "crashed", f"{type(exc).__name__}: {exc}"
        wanted = "loaded" if case.get("loads") else "refused with its cause"
        cases.append({"file": case["file"], "as": case["as"], "kind": case["kind"], "outcome": outcome,
                      "as_expected": outcome == wanted, "message": message,
                      "ms": 1e3 * (time.perf_counter() - t0)})
    return {"cases": cases, "passed": all(c["as_expected"] for c in cases)}


def kill_and_resume(scene_name: str = "beam-twist", frames: int = 40, kill_after: tuple[int, ...] = (10, 20, 30),
                    checkpoint_every: int = 8, timeout_s: float = 600.0) -> dict:
    """Run ``frepd run`` once through, then once per entry of ``kill_after``: SIGKILL the
    process once that many frames are logged, resume with --resume, and compare the states
    with the uninterrupted run bit for bit."""
    sets = {"render.width": 32, "render.height": 24, "output.checkpoint_every": checkpoint_every}
    set_args = [arg for key, value in sets.items() for arg in ("--set", f"{key}={value}")]

    def command(out: Path, *extra: str) -> list[str]:
        return [sys.executable, "-c", "from frepd.cli import app; app()", "run", scene_name, "--out", str(out),
                "--frames", str(frames), "--quiet", "--device", "cpu", *set_args, *extra]

    trials = []
    with tempfile.TemporaryDirectory(prefix="frepd-resume-") as folder:
        reference = Path(folder) / "reference"
        subprocess.run(command(reference), check=True, capture_output=True, timeout=timeout_s)
        expected = np.load(reference / "states.npz")["frames"]
        for after in kill_after:
            out = Path(folder) / f"killed_{after}"
            process = subprocess.Popen(command(out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            log, deadline = out / "stats.jsonl", time.monotonic() + timeout_s
            while process.poll() is None and time.monotonic() < deadline:
                if log.exists() and len(log.read_text().splitlines()) >= after:
                    break
                time.sleep(0.01)
            killed = process.poll() is None
            if killed:
                os.kill(process.pid, signal.SIGKILL)
            process.wait()
            logged = len(log.read_text().splitlines()) if log.exists() else 0
            resumed = subprocess.run(command(out, "--resume"), capture_output=True, text=True, timeout=timeout_s)
            states = np.load(out / "states.npz")["frames"] if (out / "states.npz").exists() else None
            same_shape = states is not None and states.shape == expected.shape
            differs = np.flatnonzero((states != expected).any(axis=(1, 2))) if same_shape else np.zeros(0, int)
            trials.append({"kill_after_frames": after, "killed": killed, "frames_logged_at_kill": logged,
                           "resume_exit_code": resumed.returncode,
                           "bitwise_equal": bool(same_shape and differs.size == 0),
                           "first_differing_frame": int(differs[0]) if differs.size else None,
                           "max_difference_m": float(np.abs(states - expected).max()) if same_shape else None})
    return {"scene": scene_name, "frames": frames, "checkpoint_every": checkpoint_every, "trials": trials,
            "passed": all(t["killed"] and t["resume_exit_code"] == 0 and t["bitwise_equal"] for t in trials)}
