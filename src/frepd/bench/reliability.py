"""Reliability measurements: a long soak of a bundled scene, the hostile-input corpus, killed
and resumed runs, and the Markdown page (docs/reliability.md) that reports them with the
extreme-parameter grid of :mod:`frepd.bench.extremes`."""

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
from collections import Counter
from collections.abc import Callable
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
    done so far (``interrupted``). Returns the record (per-frame series subsampled to at most 500
    points)."""
    from frepd.scene import SceneSim, StepFailed, load_scene

    if steps < 1:
        raise FrepdInputError(f"--steps {steps}: give at least 1 step")
    sim = SceneSim(load_scene(scene_name, overrides), device)
    frames = math.ceil(steps / sim.substeps)
    settle_frame = min(int(math.ceil(settle_s * sim.fps)), frames)
    window = max(1, int(math.ceil(REST_WINDOW_S * sim.fps)))
    masses, gravity = sim.model.masses, np.asarray(sim.model.gravity, dtype=np.float64)
    total_mass = float(masses.sum())
    g = float(np.linalg.norm(gravity))
    height = float(np.ptp(sim.positions() @ gravity)) / g if g > 0 else 0.0
    scale = total_mass * max(g, 1.0) * max(height, 1e-3)  # J: the energy of lifting it by its height
    energies, iterations, failed_steps = [], [], 0  # energies: (kinetic, potential) J per frame
    first_nan, failure, settled, interrupted = None, None, None, False
    quiet_since, rest_frame, rest_q = None, None, None  # the current run of quiet frames; the rest state
    t0 = time.perf_counter()
    try:
        for frame in range(frames + 1):
            if frame > 0:
                try:
                    stats = sim.step_frame()
                except StepFailed as exc:
                    failure = str(exc)
                    break
                iterations.append(float(np.mean([s.iterations for s in stats])))
                failed_steps += sum(bool(getattr(s, "failed", False)) for s in stats)
            q, v = sim.state.positions(), sim.state.velocities()
            if not (np.isfinite(q).all() and np.isfinite(v).all()):
                first_nan = frame
                break
            energies.append(mechanical_energy(masses, gravity, q, v))
            if frame == settle_frame:
                settled = q
            if rest_frame is None and frame >= settle_frame:
                if quiet_since is None or np.linalg.norm(q - quiet_since[1], axis=1).max() > REST_MOTION_M:
                    quiet_since = (frame, q)
                elif frame - quiet_since[0] >= window:
                    rest_frame, rest_q = quiet_since
            if progress is not None:
                progress(frame, frames)
    except KeyboardInterrupt:  # Ctrl-C: report the frames done so far
        interrupted = True
    if not energies:
        raise FrepdInputError(f"the soak of {scene_name} stopped before its first frame; nothing to report")
    kinetic, potential = (list(column) for column in zip(*energies, strict=True))
    q = sim.state.positions()
    wall_s = time.perf_counter() - t0
    total = np.asarray(kinetic) + np.asarray(potential)
    done_frames = len(total) - 1
    finite = first_nan is None
    moved = float(np.linalg.norm(q - settled, axis=1).max()) if settled is not None and finite else None
    drift = float(np.linalg.norm(q - rest_q, axis=1).max()) if rest_q is not None and finite else None
    rest = total[min(settle_frame, len(total) - 1):]
    speeds = np.sqrt(2.0 * np.asarray(kinetic[rest_frame:]) / total_mass) if rest_frame is not None else None
    growth = float(max(total.max() - total[0], rest.max() - rest[0])) / scale
    every = max(1, len(total) // 500)
    result = {
        "scene": scene_name, "overrides": overrides or {}, "device": device, "machine": machine_description(),
        "steps": done_frames * sim.substeps, "requested_steps": steps, "substeps": sim.substeps, "dt": sim.dt,
        "fps": sim.fps, "particles": sim.model.particle_count, "settle_s": settle_frame / sim.fps,
        "wall_s": wall_s, "ms_per_step": 1e3 * wall_s / max(done_frames * sim.substeps, 1),
        "mean_iterations": float(np.mean(iterations)) if iterations else None,
        "failed_steps": failed_steps, "failure": failure, "first_nan_frame": first_nan, "interrupted": interrupted,
        "energy_start_j": float(total[0]), "energy_max_j": float(total.max()), "energy_end_j": float(total[-1]),
        "energy_scale_j": scale, "height_m": height, "mass_kg": total_mass, "energy_growth": growth,
        "kinetic_end_j": float(kinetic[-1]), "rest_motion_m": REST_MOTION_M, "rest_window_s": REST_WINDOW_S,
        "rms_speed_at_rest_m_s": None if speeds is None else [float(np.median(speeds)), float(speeds.max())],
        "rest_s": None if rest_frame is None else rest_frame / sim.fps, "drift_m": drift,
        "moved_after_settle_m": moved,
        "series": {"frame": list(range(0, len(total), every)), "kinetic_j": kinetic[::every],
                   "potential_j": potential[::every]},
    }
    result["passed"] = bool(finite and failure is None and not interrupted and done_frames == frames
                            and growth <= ENERGY_GROWTH_LIMIT and drift is not None and drift < DRIFT_LIMIT_M)
    return result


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


def _table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _number(x, digits: int = 3) -> str:
    return "—" if x is None else f"{x:.{digits}g}"


def _last_half_height(record: dict) -> float | None:
    """Range of the centre of mass's height (m) over the second half of a soak, from its
    potential-energy series: ΔPE / (M·|g|), with M·|g| = energy_scale / height."""
    potential = np.asarray(record["series"]["potential_j"])
    if len(potential) < 2 or "height_m" not in record:
        return None
    weight = record["energy_scale_j"] / max(record["height_m"], 1e-3)
    half = potential[len(potential) // 2:]
    return float(half.max() - half.min()) / weight


def markdown(report: dict) -> str:
    """docs/reliability.md from a reliability report (see :func:`frepd.cli.bench_reliability`)."""
    out = ["# Reliability", "",
           "What was tried against frepd and what happened. Regenerate this page with",
           "", "```bash", report["command"], "```", "",
           f"Machine: {report['machine']}; frepd {report['version']}; written {report['date']}.", ""]
    corpus = report.get("hostile")
    if corpus:
        kinds = Counter(c["kind"] for c in corpus["cases"])
        good = Counter(c["kind"] for c in corpus["cases"] if c["as_expected"])
        out += ["## Hostile inputs", "",
                f"{len(corpus['cases'])} files of `tests/data/hostile/` (each with the message fragment it must be "
                "refused with in `expected.toml`), loaded as surfaces, solids (TetGen in a child process), tet "
                "meshes or `.frep` files. The same files go through `frepd make` / `frepd export` in "
                "`tests/test_hostile.py` (exit code 2, one line, nothing written).", "",
                _table(["kind of input", "files", "handled as expected"],
                       [[k, n, good[k]] for k, n in sorted(kinds.items())]), "",
                "Every outcome:", "",
                _table(["file", "loaded as", "outcome", "message"],
                       [[c["file"], c["as"], c["outcome"], (c["message"] or "")[:160]] for c in corpus["cases"]]),
                ""]
    soak_record = report.get("soak")
    if soak_record:
        s = soak_record
        out += ["## Soak", "",
                f"`{s['scene']}` for {s['steps']} PD steps (dt = {s['dt']:.4g} s, {s['particles']} particles, "
                f"{s['device']}, {s['ms_per_step']:.1f} ms per step, {s['wall_s'] / 60:.1f} min), no input after the "
                f"start. Passed: **{'yes' if s['passed'] else 'no'}**"
                + (f" (stopped by hand after {s['steps']} of {s['requested_steps']} steps: the checks below cover "
                   "the steps done)" if s.get("interrupted") else "") + ".", "",
                f"*At rest* means: for {REST_WINDOW_S:g} s no vertex moves more than "
                f"{s.get('rest_motion_m', REST_MOTION_M) * 1e3:g} mm from where it was, from the first such frame at "
                f"or after {s['settle_s']:.3g} s (a rocking object has no speed at each turn, so one quiet frame is "
                "not rest). The drift is the largest vertex displacement from that frame to the end. The rms speed "
                "√(2·KE/M) at rest measures the vibration that remains (in float32 a few micrometres in amplitude; "
                "it decays in float64).", "",
                _table(["check", "measured", "limit"], [
                    ["non-finite state", "none" if s["first_nan_frame"] is None else f"frame {s['first_nan_frame']}",
                     "none"],
                    ["failed steps", s["failed_steps"], "reported in the stats, state kept finite"],
                    ["energy rise above the start (of M·g·height)", _number(s["energy_growth"]),
                     f"{ENERGY_GROWTH_LIMIT:g}"],
                    ["at rest from (s)", _number(s.get("rest_s")), f"not before {s['settle_s']:.3g} s"],
                    ["drift of the resting object, from then to the end (m)", _number(s["drift_m"]),
                     f"{DRIFT_LIMIT_M:g}"],
                    [f"moved from {s['settle_s']:.3g} s to the end, settling included (m)",
                     _number(s.get("moved_after_settle_m")), "—"],
                    ["kinetic energy at the end (J)", _number(s["kinetic_end_j"]), "—"],
                    ["rms speed at rest, median / largest (m/s)",
                     " / ".join(_number(x) for x in s["rms_speed_at_rest_m_s"]) if s.get("rms_speed_at_rest_m_s")
                     else "—", "—"],
                    ["rise or fall of the centre of mass over the last half (m)", _number(_last_half_height(s)), "—"],
                    ["mean iterations per step", _number(s["mean_iterations"]), "—"]]), ""]
    resume = report.get("resume")
    if resume:
        out += ["## Kill and resume", "",
                f"`frepd run {resume['scene']}` for {resume['frames']} frames (checkpoint every "
                f"{resume['checkpoint_every']} frames), killed with SIGKILL, then `--resume`d; the states compared "
                "bit for bit with an uninterrupted run.", "",
                _table(["killed after (frames logged)", "killed", "resume exit code", "states bitwise equal",
                        "first differing frame", "largest difference (m)"],
                       [[t["frames_logged_at_kill"], t["killed"], t["resume_exit_code"], t["bitwise_equal"],
                         t["first_differing_frame"], _number(t["max_difference_m"])] for t in resume["trials"]]), ""]
    out += ["## Extreme parameters", ""]
    grid = report.get("grid")
    if grid:
        g = report.get("grid_summary") or {}
        ratios = g.get("stiff_drop_height_ratio", {})
        out += ["`frepd.bench.extremes` (the models of `tests/test_extreme.py`): a 0.3 m box of 162 tets (ν = 0.3, "
                "1000 kg/m³) 5 cm above the ground and a 0.5 m square shell of 128 triangles (2 mm, 300 kg/m³) "
                "0.3 m above it; starts: dropped at rest, inverted (mirrored), crushed to 1 % (the box's height, the "
                "shell's width) and pins pulled to three times their distance (the box's two x faces, two corners "
                "of the shell); and the bundled spot (9621 tets) scaled to 1 m, dropped from 5 cm; 64 iterations, "
                "float32 (and the stiffest shell in float64 too), on the CPU, "
                f"{_number(g.get('duration_s'))} s of simulated time per case (whole steps of "
                "dt).", "",
                f"{g.get('finite')} of {g.get('cases')} cases finite, {g.get('energy_bounded')} with the energy "
                f"bounded, {g.get('with_failed_steps')} with failed steps (the iteration broke down: a non-finite "
                "objective or the guard out of restarts; said in the step's stats, state kept finite). "
                + " ".join(f"The stiffest dropped {body} (E = {_number(g.get('stiffest_pa'))} Pa) ends at a height "
                           "ratio of " + ", ".join(f"{_number(v[0], 4)} … {_number(v[1], 4)} with {m}"
                                                  for m, v in by_method.items() if v) + "."
                           for body, by_method in ratios.items()), "",
                "*unconverged steps*: steps whose gradient did not fall to 1 % of its start (or of the weight) in "
                "64 iterations, including those that ran past their best iterate and kept it; a very stiff or "
                "large step that K iterations cannot converge is reported so, and stays bounded.", "",
                "*energy bounded*: the kinetic + gravitational energy of the free particles (pinned ones are "
                "kinematic input: pulled to their targets in one step, they move at hundreds of m/s in it) never "
                "rose above its start by more than the elastic energy the start stores + 0.1 % of M·g·(0.3 m); the "
                "stored energy is PD's potential ½ Σ w ‖A q − P(A q)‖² over every constraint group at the start "
                "with the pins at their targets, evaluated by frepd's own projections. `energy_rise_j` in the JSON "
                "gives the rise. *inverted tets*: tetrahedra inside out at the end. *height ratio*: the solid's height "
                "at the end over its rest height (an inverted or crushed stiff box, launched by the energy it stored, "
                "may still tumble at 0.6 s, and a turned cube spans up to √3 ≈ 1.73 of its edge; a dropped stiff "
                "box is at rest). Shells report neither (—).", "",
                "*Not bounded*: "
                + ("; ".join(f"{_number(r['E_pa'])} Pa {r['body']} ({r['start']}, dt = 1/{round(1 / r['dt_s'])}, "
                             f"{r['method']}, {r.get('precision', 'float32')}): +{_number(r['energy_rise_j'])} J"
                             for r in grid if r["finite"] and not r["energy_bounded"]) or "none")
                + ". The 2 mm shell at 1 GPa carries membrane forces about 1e4 times its weight: it stays bounded "
                "in float32 because every constraint writes its force w (p - A S q) c_j, formed where it is small "
                "(right-hand sides w p c_j, reduced by K q after the gather, left rounding larger than its weight); "
                "the float64 rows below are the check.", "",
                _table(["E (Pa)", "dt (s)", "body", "start", "method", "precision", "finite", "failed steps",
                        "unconverged steps", "energy bounded", "inverted tets", "height ratio"],
                       [[_number(r["E_pa"]), f"1/{round(1 / r['dt_s'])}", r["body"], r["start"], r["method"],
                         r.get("precision", "float32"),
                         "yes" if r["finite"] else f"no (step {r.get('first_non_finite_step')})",
                         f"{r['failed_steps']} of {r['steps']}", r.get("unconverged_steps", "—"),
                         "yes" if r["energy_bounded"] else "**no**",
                         "—" if r["inverted_tets"] is None else r["inverted_tets"], _number(r["height_ratio"], 4)]
                        for r in grid]), ""]
    else:
        out += ["Not run for this page (`--no-extremes`); `frepd bench reliability` runs the grid of "
                "`frepd.bench.extremes` by default.", ""]
    out += ["## Fuzzing", "",
            "`tests/test_fuzz.py` (hypothesis): random `.frep` documents and mutations of valid ones, random "
            "surface and tet-mesh files (malformed ones refused with FrepdInputError, valid ones load), scene "
            "files with random overrides, and property tests of the polar decomposition (against numpy's SVD in "
            "float64), the surface height over a point (against a dense float64 search) and the patch frames.", ""]
    return "\n".join(out)
