"""The Markdown page docs/reliability.md from a reliability report: the hostile-input corpus, the
soak and kill-and-resume of :mod:`frepd.bench.reliability`, and the extreme-parameter grid of
:mod:`frepd.bench.extremes`."""

from __future__ import annotations

from collections import Counter

import numpy as np

from frepd.bench.reliability import DRIFT_LIMIT_M, ENERGY_GROWTH_LIMIT, REST_MOTION_M, REST_WINDOW_S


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


def _intro(report: dict) -> list[str]:
    """The title, the command that regenerates the page, the machine and the date."""
    return ["# Reliability", "",
            "What was tried against frepd and what happened. Regenerate this page with",
            "", "```bash", report["command"], "```", "",
            f"Machine: {report['machine']}; frepd {report['version']}; written {report['date']}.", ""]


def _hostile_section(corpus: dict) -> list[str]:
    """The hostile-input counts per kind and every outcome, from :func:`frepd.bench.reliability.hostile_corpus`."""
    kinds = Counter(c["kind"] for c in corpus["cases"])
    good = Counter(c["kind"] for c in corpus["cases"] if c["as_expected"])
    return ["## Hostile inputs", "",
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


def _soak_checks(s: dict) -> str:
    """The table of a soak record's checks, each with its limit."""
    return _table(["check", "measured", "limit"], [
        ["non-finite state", "none" if s["first_nan_frame"] is None else f"frame {s['first_nan_frame']}", "none"],
        ["failed steps", s["failed_steps"], "reported in the stats, state kept finite"],
        ["energy rise above the start (of M·g·height)", _number(s["energy_growth"]), f"{ENERGY_GROWTH_LIMIT:g}"],
        ["at rest from (s)", _number(s.get("rest_s")), f"not before {s['settle_s']:.3g} s"],
        ["drift of the resting object, from then to the end (m)", _number(s["drift_m"]), f"{DRIFT_LIMIT_M:g}"],
        [f"moved from {s['settle_s']:.3g} s to the end, settling included (m)",
         _number(s.get("moved_after_settle_m")), "—"],
        ["kinetic energy at the end (J)", _number(s["kinetic_end_j"]), "—"],
        ["rms speed at rest, median / largest (m/s)",
         " / ".join(_number(x) for x in s["rms_speed_at_rest_m_s"]) if s.get("rms_speed_at_rest_m_s") else "—", "—"],
        ["rise or fall of the centre of mass over the last half (m)", _number(_last_half_height(s)), "—"],
        ["mean iterations per step", _number(s["mean_iterations"]), "—"]])


def _settings(s: dict) -> str:
    """The scene settings a soak changed (its overrides but the outputs), as a clause."""
    changed = {k: v for k, v in s.get("overrides", {}).items() if not k.startswith("output.")}
    return (" with " + ", ".join(f"`{k} = {v}`" for k, v in changed.items())) if changed else ""


def _soak_section(s: dict) -> list[str]:
    """The soak section from a :func:`frepd.bench.reliability.soak` record."""
    return ["## Soak", "",
            f"`{s['scene']}` for {s['steps']} PD steps (dt = {s['dt']:.4g} s, {s['particles']} particles, "
            f"{s['device']}, {s['ms_per_step']:.1f} ms per step, {s['wall_s'] / 60:.1f} min){_settings(s)}, no input "
            f"after the start. Passed: **{'yes' if s['passed'] else 'no'}**"
            + (f" (stopped by hand after {s['steps']} of {s['requested_steps']} steps: the checks below cover "
               "the steps done)" if s.get("interrupted") else "") + ".", "",
            f"*At rest* means: for {REST_WINDOW_S:g} s no vertex moves more than "
            f"{s.get('rest_motion_m', REST_MOTION_M) * 1e3:g} mm from where it was, from the first such frame at "
            f"or after {s['settle_s']:.3g} s (a rocking object has no speed at each turn, so one quiet frame is "
            "not rest). The drift is the largest vertex displacement from that frame to the end. The rms speed "
            "√(2·KE/M) at rest measures the vibration that remains (in float32 a few micrometres in amplitude; "
            "it decays in float64).", "",
            _soak_checks(s), ""]


def _resume_section(resume: dict) -> list[str]:
    """The trials of :func:`frepd.bench.reliability.kill_and_resume`."""
    return ["## Kill and resume", "",
            f"`frepd run {resume['scene']}` for {resume['frames']} frames (checkpoint every "
            f"{resume['checkpoint_every']} frames), killed with SIGKILL, then `--resume`d; the states compared "
            "bit for bit with an uninterrupted run.", "",
            _table(["killed after (frames logged)", "killed", "resume exit code", "states bitwise equal",
                    "first differing frame", "largest difference (m)"],
                   [[t["frames_logged_at_kill"], t["killed"], t["resume_exit_code"], t["bitwise_equal"],
                     t["first_differing_frame"], _number(t["max_difference_m"])] for t in resume["trials"]]), ""]


def _height_ratios(g: dict) -> str:
    """Sentences on the end height ratio (least … most, per method) of the stiffest dropped solids,
    from the grid summary ``g``."""
    return " ".join(f"The stiffest dropped {body} (E = {_number(g.get('stiffest_pa'))} Pa) ends at a height ratio of "
                    + ", ".join(f"{_number(v[0], 4)} … {_number(v[1], 4)} with {m}" for m, v in by_method.items() if v)
                    + "." for body, by_method in g.get("stiff_drop_height_ratio", {}).items())


def _grid_setup(g: dict) -> list[str]:
    """What the extreme-parameter grid runs and its counts, from the grid summary ``g``."""
    return ["`frepd.bench.extremes` (the models of `tests/test_extreme.py`): a 0.3 m box of 162 tets (ν = 0.3, "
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
            + _height_ratios(g), ""]


def _unbounded_rows(grid: list[dict]) -> str:
    """The finite grid rows whose energy was not bounded, each with its rise (J), or "none"."""
    return "; ".join(f"{_number(r['E_pa'])} Pa {r['body']} ({r['start']}, dt = 1/{round(1 / r['dt_s'])}, "
                     f"{r['method']}, {r.get('precision', 'float32')}): +{_number(r['energy_rise_j'])} J"
                     for r in grid if r["finite"] and not r["energy_bounded"]) or "none"


def _grid_terms(grid: list[dict]) -> list[str]:
    """What the grid table's columns mean, and the rows whose energy was not bounded."""
    return ["*unconverged steps*: steps whose gradient did not fall to 1 % of its start (or of the weight) in "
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
            "*Not bounded*: " + _unbounded_rows(grid)
            + ". The 2 mm shell at 1 GPa carries membrane forces about 1e4 times its weight: it stays bounded "
            "in float32 because every constraint writes its force w (p - A S q) c_j, formed where it is small "
            "(right-hand sides w p c_j, reduced by K q after the gather, left rounding larger than its weight); "
            "the float64 rows below are the check.", ""]


def _grid_table(grid: list[dict]) -> str:
    """One table row per grid case."""
    return _table(["E (Pa)", "dt (s)", "body", "start", "method", "precision", "finite", "failed steps",
                   "unconverged steps", "energy bounded", "inverted tets", "height ratio"],
                  [[_number(r["E_pa"]), f"1/{round(1 / r['dt_s'])}", r["body"], r["start"], r["method"],
                    r.get("precision", "float32"),
                    "yes" if r["finite"] else f"no (step {r.get('first_non_finite_step')})",
                    f"{r['failed_steps']} of {r['steps']}", r.get("unconverged_steps", "—"),
                    "yes" if r["energy_bounded"] else "**no**",
                    "—" if r["inverted_tets"] is None else r["inverted_tets"], _number(r["height_ratio"], 4)]
                   for r in grid])


def _grid_section(report: dict) -> list[str]:
    """The extreme-parameter grid section, or a line saying the grid was not run."""
    grid = report.get("grid")
    if not grid:
        return ["## Extreme parameters", "",
                "Not run for this page (`--no-extremes`); `frepd bench reliability` runs the grid of "
                "`frepd.bench.extremes` by default.", ""]
    return ["## Extreme parameters", "", *_grid_setup(report.get("grid_summary") or {}), *_grid_terms(grid),
            _grid_table(grid), ""]


FUZZING_SECTION = ["## Fuzzing", "",
                   "`tests/test_fuzz.py` (hypothesis): random `.frep` documents and mutations of valid ones, random "
                   "surface and tet-mesh files (malformed ones refused with FrepdInputError, valid ones load), scene "
                   "files with random overrides, and property tests of the polar decomposition (against numpy's SVD "
                   "in float64), the surface height over a point (against a dense float64 search) and the patch "
                   "frames.", ""]


def markdown(report: dict) -> str:
    """docs/reliability.md from a reliability report (see :func:`frepd.cli.bench_reliability`): the
    sections of the hostile inputs, soak and kill-and-resume where the report has them, then the
    extreme-parameter grid (or a line saying it was not run) and the fuzzing."""
    out = _intro(report)
    if report.get("hostile"):
        out += _hostile_section(report["hostile"])
    if report.get("soak"):
        out += _soak_section(report["soak"])
    if report.get("resume"):
        out += _resume_section(report["resume"])
    return "\n".join(out + _grid_section(report) + FUZZING_SECTION)
