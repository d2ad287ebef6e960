"""Mutation check: does the test suite catch deliberate one-line bugs in frepd's core?

Each mutation replaces one exact snippet of one source file (the snippet must occur there
exactly once) and names the test files that must fail because of it. The tool copies the
repository's tracked files to a temporary folder, applies one mutation at a time there (the
real tree is never touched), runs ``python -m pytest -x -q FILES`` in the copy with the copy's
``src`` first on PYTHONPATH, and reports each mutation as

* caught: the tests failed (or could not even be collected);
* missed: the tests passed with the bug in place (a test to write);
* timeout: the tests ran past ``--timeout`` (counted as caught, flagged);
* stale: the snippet no longer occurs exactly once (the code moved: update the entry).

Usage::

    python tools/mutants.py --list
    python tools/mutants.py --only polar-volume-fallback-unchanged --only frep-version-gt
    python tools/mutants.py --report docs/mutants.md        # every mutation (long: about an hour)

Exit status 0 when every selected mutation is caught, 1 otherwise. Warp caches kernels by the
hash of their source, so a mutated kernel is compiled afresh (slow the first time only).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_TIMEOUT_S = 900


@dataclass(frozen=True)
class Mutation:
    name: str
    path: str  # relative to the repository root
    original: str  # must occur exactly once in the file
    replacement: str
    tests: tuple[str, ...]  # test files (relative to the repository root) that must catch it
    why: str = ""


def m(name: str, path: str, original: str, replacement: str, tests: str | tuple[str, ...], why: str = "") -> Mutation:
    tests = (tests,) if isinstance(tests, str) else tests
    return Mutation(name, path, original, replacement, tuple(f"tests/{t}" for t in tests), why)


K = "src/frepd/kernels/"
PD = "src/frepd/solvers/pd/"
PDK = PD + "kernels/"  # the PD solver's own kernels
MUTATIONS: list[Mutation] = [
    # --- projections (kernels/polar.py, kernels/constraints.py)
    m("polar-volume-fallback-unchanged", K + "polar.py",
      "    U, s, V = svd_proper(G)\n    for _ in range(VOLUME_PROJECTION_NEWTON_STEPS):",
      "    return G\n    U, s, V = svd_proper(G)\n    for _ in range(VOLUME_PROJECTION_NEWTON_STEPS):",
      "test_polar.py", "the badly conditioned volume projection returns G unchanged"),
    m("polar-strain-clamp-upper", K + "polar.py",
      "wp.clamp(s[0], lo, hi), wp.clamp(s[1], lo, hi), wp.clamp(s[2], lo, hi)",
      "wp.clamp(s[0], lo, hi), wp.clamp(s[1], lo, hi), wp.clamp(s[2], lo, lo)", "test_polar.py"),
    m("polar-strain-one-sided-limits", K + "polar.py",
      "    if lo >= Real(1.0) and hi <= Real(1.0):\n        return polar_rotation(G)",
      "    if lo >= Real(1.0) or hi <= Real(1.0):\n        return polar_rotation(G)", "test_polar.py",
      "a one-sided limit [1, 1.2] taken for the rotation"),
    m("polar-invariants-i2", K + "polar.py", "i2 = s1 * s2 + s2 * s3 + s3 * s1", "i2 = s1 * s2 + s2 * s3 + s3 * s3",
      "test_polar.py"),
    m("polar-eigenvalue-angle", K + "polar.py", "phi = wp.acos(r) / Real(3.0)", "phi = wp.acos(r) / Real(2.0)",
      "test_polar.py"),
    m("polar-volume-newton-half-steps", K + "polar.py", "k = -excess / symmetric_squared_norm(ad, ao)",
      "k = -excess / symmetric_squared_norm(ad, ao) * Real(0.5)", "test_polar.py"),
    m("polar-volume-far-target", K + "polar.py", "return polar_rotation(G) * wp.pow(target, Real(1.0 / 3.0))",
      "return polar_rotation(G) * wp.pow(target, Real(1.0 / 2.0))", "test_polar.py"),
    m("polar-membrane-b", K + "polar.py", "b = (t1 - t2) / (s1 - s2)", "b = (t1 - t2) / (s1 + s2)", "test_polar.py"),
    m("constraints-slot-of-vertex-0", K + "constraints.py", "slots[base + 0] = Vec3(-(f1 + f2 + f3))",
      "slots[base + 0] = Vec3(-(f1 + f2))", "test_fused.py", "forces no longer sum to zero"),
    m("constraints-edge-without-move", K + "constraints.py",
      "return (WVec3(q_start[j]) - WVec3(q_start[i])) + (WVec3(q[j]) - WVec3(q[i]))",
      "return WVec3(q_start[j]) - WVec3(q_start[i])", "test_precision.py", "the iterate's move no longer strains"),
    m("constraints-energy-half", K + "constraints.py", "return Real(Wide(0.5) * w * wp.ddot(d, d))",
      "return Real(Wide(0.25) * w * wp.ddot(d, d))", "test_fused.py"),
    m("constraints-trace-invariant", K + "constraints.py", "i2 = Wide(0.5) * (x * x - trace)",
      "i2 = Wide(0.5) * (x * x + trace)", "test_fused.py"),
    m("constraints-fused-far-volume", K + "constraints.py", "return R * wp.pow(target, Wide(1.0 / 3.0))",
      "return R", "test_fused.py"),
    # --- contact and friction (solvers/pd/kernels/contact.py, the friction point in residual.py)
    m("contact-plane-offset-sign", PDK + "collider_distance.py", "return wp.dot(x - position, size) - offset, size",
      "return wp.dot(x - position, size) + offset, size", "test_physics.py"),
    m("contact-box-face", PDK + "collider_distance.py", "    if d[1] > d[k]:\n        k = 1",
      "    if d[1] < d[k]:\n        k = 1",
      "test_physics.py", "a vertex inside a box leaves through the wrong face"),
    m("contact-distance-in-float32", PDK + "contact.py", "return W.Vec3(x_start) + W.Vec3(move)",
      "return W.Vec3(x_start + move)",
      "test_collider_distance.py", "the collider's distance rounded to ulp(|x|) again"),
    m("contact-first-touch-friction", PDK + "contact.py", "limit = colliders.frictions[c] * depth",
      "limit = colliders.frictions[c] * depth * Real(4.0)", "test_friction.py"),
    m("friction-disc-radius", PDK + "residual.py", "hold = mu * normal_force / k",
      "hold = mu * normal_force / k * Real(2.0)",
      "test_friction.py"),
    # --- residual, combine, Chebyshev weights, reductions, guard (solvers/pd/kernels/)
    m("residual-inertia-energy", PDK + "residual.py", "vertex_energy[i] = Real(0.5) * m * wp.dot(d, d)",
      "vertex_energy[i] = m * wp.dot(d, d)", "test_solver.py"),
    m("combine-momentum-weight", PDK + "combine.py", "(qi - q_previous[i]) * (omega - Real(1.0)))",
      "(qi - q_previous[i]) * (omega - Real(1.0)) * Real(0.9))", "test_chebyshev_weights.py"),
    m("chebyshev-first-omega", PDK + "combine.py", "omega = Real(2.0) / (Real(2.0) - rho * rho)",
      "omega = Real(4.0) / (Real(4.0) - rho * rho)", "test_chebyshev_weights.py",
      "a wrong first ω that still converges"),
    m("chebyshev-recurrence", PDK + "combine.py", "omega = Real(4.0) / (Real(4.0) - rho * rho * omega)",
      "omega = Real(4.0) / (Real(4.0) - rho * omega)", "test_chebyshev_weights.py"),
    m("chebyshev-delay-off-by-one", PDK + "combine.py", "if chebyshev == 0 or since < delay:",
      "if chebyshev == 0 or since < delay - 1:", "test_chebyshev_weights.py"),
    m("reduction-blocks-overwrite", PDK + "reductions.py",
      "wp.tile_store(out, wp.tile_sum(tile), offset=out_offset + b)",
      "wp.tile_store(out, wp.tile_sum(tile), offset=out_offset)", "test_solver.py",
      "every block's sum lands in the first block's slot"),
    m("reduction-pair-wrong-array", PDK + "reductions.py", "wp.tile_store(b_out, wp.tile_sum(tb), offset=b)",
      "wp.tile_store(b_out, wp.tile_sum(ta), offset=b)", "test_solver.py"),
    m("guard-keeps-rho", PDK + "convergence.py", "wp.max(Real(1.0) - lost * (Real(1.0) - rho), Real(0.0))",
      "wp.max(Real(1.0) - (Real(1.0) - rho), Real(0.0))", "test_solver.py"),
    # --- global steps (solvers/pd/steps/)
    m("step-jacobi-unrelaxed", PD + "steps/jacobi.py", "relaxed = True", "relaxed = False", "test_solver.py"),
    m("step-chebyshev-off", PD + "steps/chebyshev.py", "chebyshev = True", "chebyshev = False",
      "test_chebyshev_weights.py"),
    m("step-direct-solves-held-rows", PD + "steps/direct.py", "free = np.flatnonzero(~held)",
      "free = np.flatnonzero(held | ~held)", "test_physics.py"),
    m("step-cg-one-iteration", PD + "steps/cg.py", "maxiter=self.cg_iterations", "maxiter=1", "test_solver.py",
      "cg_iterations ignored: one CG iteration per global step"),
    m("step-direct-chebyshev-untuned", PD + "steps/direct_chebyshev.py", 'tuning = "direct"', 'tuning = "none"',
      "test_tuning.py"),
    # --- tuning (solvers/pd/tuning.py)
    m("tuning-horizon-cap", PD + "tuning.py", "max(1.0 - HORIZON / iterations**2, 0.0)",
      "max(1.0 - HORIZON / iterations, 0.0)", "test_tuning.py"),
    m("tuning-spectral-damping", PD + "tuning.py", "1.0 - math.sqrt(2.0) * gap)", "1.0 - gap)", "test_tuning.py"),
    m("tuning-worst-probe", PD + "tuning.py", "best = candidates[int(np.argmin(scores))]",
      "best = candidates[int(np.argmax(scores))]", "test_tuning.py"),
    # --- Anderson's safeguard, the coarse correction
    m("anderson-safeguard-accepts-all", PDK + "anderson.py", "        if change < Real(0.0):",
      "        if change < Real(1.0e30):", "test_anderson.py"),
    m("coarse-residual-without-stiffness", PDK + "coarse.py", "r = increment[i] * (m + diagonal[i])",
      "r = increment[i] * m", "test_coarse.py"),
    m("coarse-increment-sign", PDK + "coarse.py", "increment[i] = increment[i] - ad / (m + diagonal[i])",
      "increment[i] = increment[i] + ad / (m + diagonal[i])", "test_coarse.py"),
    # --- patch frames and the free-form field
    m("field-value-power", K + "patches.py", "value = value + amplitudes[i] * q * q * q",
      "value = value + amplitudes[i] * q * q", "test_patches.py"),
    m("field-gradient-factor", K + "patches.py", "g = g - Ad * (Real(6.0) * amplitudes[i] * q * q)",
      "g = g - Ad * (Real(3.0) * amplitudes[i] * q * q)", "test_patches.py"),
    m("frames-shell-apex", K + "patches.py", "a = (e1 + e2) / Real(3.0) + c / area2 * wp.sqrt(area2)",
      "a = (e1 + e2) / Real(2.0) + c / area2 * wp.sqrt(area2)", "test_patches.py"),
    m("frames-e2-handedness", "src/frepd/geometry/patches.py", "return e1, np.cross(n, e1), n",
      "return e1, np.cross(e1, n), n", "test_patches.py"),
    m("frames-height-along-normal", "src/frepd/geometry/patches.py",
      'centers = np.einsum("kj,kjd->kd", pert["barycentric"], X) + pert["height"][:, None] * n[p]',
      'centers = np.einsum("kj,kjd->kd", pert["barycentric"], X) - pert["height"][:, None] * n[p]',
      "test_patches.py"),
    # --- exact ray casting: root isolation by Bernstein subdivision between breakpoints
    m("roots-taylor-shift", K + "patches.py", "d[j] = d[j] + s0 * d[j + 1]", "d[j] = d[j] - s0 * d[j + 1]",
      "test_raycast.py"),
    m("roots-quintic-coefficient", K + "patches.py", "c[5] = c[5] + f * Real(3.0) * q1 * q2 * q2",
      "c[5] = c[5] + f * Real(2.0) * q1 * q2 * q2", "test_raycast.py",
      "a term of f·Q³ that survives at a breakpoint (where Q = 0, terms with q0 vanish)"),
    m("roots-two-sign-changes-refined", K + "patches.py", "        if changes == 1:\n",
      "        if changes >= 1:\n", "test_raycast.py", "an interval with two crossings refined as if one"),
    # --- .frep and scene validation
    m("frep-version-gt", "src/frepd/io/frep_format.py", "if v != FORMAT_VERSION:", "if v > FORMAT_VERSION:",
      "test_validation.py", "version 0 and -1 files load"),
    m("frep-two-sources", "src/frepd/io/frep_format.py", "if (self.path is None) == (self.vertices is None):",
      "if self.path is None and self.vertices is None:", "test_validation.py"),
    m("patch-barycentric-sum-dropped", "src/frepd/geometry/patches.py",
      "(np.abs(bary.sum(axis=1) - 1) > 1e-9) | (bary < 0).any(axis=1)", "(bary < 0).any(axis=1)",
      "test_validation.py", "[0.34, 0.34, 0.34] loads"),
    m("patch-zero-radius", "src/frepd/geometry/patches.py", 'bad = np.flatnonzero((pert["radii"] <= 0).any(axis=1))',
      'bad = np.flatnonzero((pert["radii"] < 0).any(axis=1))', "test_validation.py"),
    m("scene-dt-whole-steps", "src/frepd/scene/schema.py",
      "if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:", "if round(steps) < 1:", "test_validation.py"),
    m("scene-key-times-equal", "src/frepd/scene/schema.py", "if any(b.t <= a.t for a, b",
      "if any(b.t < a.t for a, b", "test_validation.py"),
    m("scene-unique-names", "src/frepd/scene/schema.py", "if len(set(names)) != len(names):",
      "if len(set(names)) > len(names):", "test_validation.py"),
    # --- checkpoints and resume (run.py)
    m("resume-ignores-checkpoint", "src/frepd/run.py", "    return _latest_checkpoint(out)\n", "    return None\n",
      "test_run.py", "a resume that starts over matches bitwise: only resumed_from tells"),
    m("resume-state-not-restored", "src/frepd/run.py", "self.sim.restore(data)", "data.close()",
      "test_run.py"),
    m("checkpoint-drops-the-new-one", "src/frepd/run.py", "if old != path:", "if old == path:", "test_run.py"),
]


def tracked_files() -> list[str]:
    command = ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"]
    out = subprocess.run(command, cwd=REPO, capture_output=True, check=True).stdout
    return [p for p in out.decode().split("\0") if p and (REPO / p).is_file()]


def copy_tree(target: Path) -> None:
    """The working tree's tracked files (as they are now, edits included) under ``target``."""
    for rel in tracked_files():
        dst = target / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / rel, dst)


def occurrences(mutation: Mutation, root: Path = REPO) -> int:
    path = root / mutation.path
    return path.read_text().count(mutation.original) if path.is_file() else 0


def run_tests(root: Path, tests: tuple[str, ...], timeout_s: float) -> tuple[str, float, str]:
    """(outcome, seconds, last output lines) of ``pytest -x -q tests`` in the copy ``root``."""
    env = dict(os.environ, PYTHONPATH=str(root / "src"), PYTHONDONTWRITEBYTECODE="1")
    start = time.monotonic()
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests]
    try:
        done = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return "timeout", time.monotonic() - start, ""
    seconds = time.monotonic() - start
    tail = "\n".join((done.stdout + done.stderr).strip().splitlines()[-3:])
    if done.returncode == 0:
        return "missed", seconds, tail
    if done.returncode in (1, 2):  # tests failed, or collection failed on the mutated import
        return "caught", seconds, tail
    return f"error (pytest exit {done.returncode})", seconds, tail


def mutate_and_test(root: Path, mutation: Mutation, timeout_s: float) -> dict:
    """Apply ``mutation`` in the copy ``root``, run its tests, restore the file."""
    if occurrences(mutation, root) != 1:
        return {"outcome": "stale", "seconds": 0.0, "tail": f"snippet found {occurrences(mutation, root)} times"}
    path = root / mutation.path
    original = path.read_text()
    path.write_text(original.replace(mutation.original, mutation.replacement, 1))
    try:
        outcome, seconds, tail = run_tests(root, mutation.tests, timeout_s)
    finally:
        path.write_text(original)
    return {"outcome": outcome, "seconds": seconds, "tail": tail}


def run_all(mutations: list[Mutation], jobs: int, timeout_s: float, baseline: bool) -> dict[str, dict]:
    results: dict[str, dict] = {}
    commit = commit_description()
    with tempfile.TemporaryDirectory(prefix="frepd-mutants-") as tmp:
        roots = [Path(tmp) / f"copy{i}" for i in range(jobs)]
        for root in roots:
            copy_tree(root)
        if baseline:
            tests = tuple(sorted({t for mu in mutations for t in mu.tests}))
            outcome, seconds, tail = run_tests(roots[0], tests, timeout_s * 2)
            print(f"baseline ({len(tests)} files, {seconds:.0f} s): {'passes' if outcome == 'missed' else 'FAILS'}")
            if outcome != "missed":
                raise SystemExit(f"the unmutated tests do not pass, so nothing can be judged:\n{tail}")
        free = list(roots)

        def one(mutation: Mutation) -> None:
            root = free.pop()
            try:
                result = mutate_and_test(root, mutation, timeout_s)
            finally:
                free.append(root)
            result.update(commit=commit, date=datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"))
            results[mutation.name] = result
            print(f"{result['outcome']:>8}  {result['seconds']:6.0f} s  {mutation.name}", flush=True)
            if result["outcome"] not in ("caught", "timeout"):
                print("          " + result["tail"].replace("\n", "\n          "), flush=True)

        with ThreadPoolExecutor(max_workers=jobs) as pool:
            list(pool.map(one, mutations))
    return results


def commit_description() -> str:
    head = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=REPO, capture_output=True,
                          text=True, check=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                           capture_output=True, text=True, check=True).stdout.strip()
    return head + (" (with uncommitted edits)" if dirty else "")


RESULTS_MARK = "<!-- mutation results (tools/mutants.py reads this back): "


def previous_results(path: Path) -> dict[str, dict]:
    """The results an earlier report at ``path`` holds (empty if none)."""
    if not path.is_file():
        return {}
    text = path.read_text()
    if RESULTS_MARK not in text:
        return {}
    return json.loads(text.split(RESULTS_MARK, 1)[1].rsplit(" -->", 1)[0])


def write_report(path: Path, results: dict[str, dict]) -> None:
    """The markdown report of every mutation: this run's results (``results``), and for
    mutations not run this time the earlier report's, each row naming the commit it ran on."""
    merged = {name: r for name, r in previous_results(path).items() if name in {mu.name for mu in MUTATIONS}}
    merged.update({name: {k: v for k, v in r.items() if k != "tail"} for name, r in results.items()})
    counts = {o: sum(r["outcome"] == o for r in merged.values()) for o in ("caught", "timeout", "missed", "stale")}
    commits = sorted({r["commit"] for r in merged.values()})
    lines = [
        "# Mutation check",
        "",
        "`tools/mutants.py` makes each of the one-line bugs below in a temporary copy of the repository",
        "and runs the test files named next to it (`pytest -x -q`); every bug must make them fail. Run it",
        "after changing the code it covers: `python tools/mutants.py --report docs/mutants.md` runs every",
        "mutation (about an hour on two cores), `--only NAME` (repeatable) re-runs some and updates",
        "their rows, `--list` lists them and says which no longer apply (stale: the code moved).",
        "",
        f"Commit{'s' if len(commits) > 1 else ''} of these results: {', '.join(commits)}; "
        f"{len(merged)} of {len(MUTATIONS)} mutations run: **{counts['caught'] + counts['timeout']} caught**"
        f" ({counts['timeout']} by timeout), {counts['missed']} missed, {counts['stale']} stale.",
        "",
        "| mutation | file | change | tests | result | s | commit, date |",
        "|---|---|---|---|---|---|---|",
    ]
    for mu in MUTATIONS:
        r = merged.get(mu.name)
        change = f"`{_one_line(mu.original)}` → `{_one_line(mu.replacement)}`"
        tests = ", ".join(t.removeprefix("tests/") for t in mu.tests)
        ran = f"{r['outcome']} | {r['seconds']:.0f} | {r['commit']}, {r['date']}" if r else "not run | | "
        lines.append(f"| {mu.name} | {mu.path.removeprefix('src/frepd/')} | {change} | {tests} | {ran} |")
    lines += ["", RESULTS_MARK + json.dumps(merged, sort_keys=True) + " -->"]
    path.write_text("\n".join(lines) + "\n")


def _one_line(snippet: str) -> str:
    text = " ⏎ ".join(part.strip() for part in snippet.strip("\n").splitlines())
    return (text if len(text) <= 90 else text[:87] + "...").replace("|", "\\|")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--list", action="store_true", help="list the mutations (and whether each applies) and exit")
    parser.add_argument("--only", action="append", default=[], metavar="NAME", help="run this mutation (repeatable)")
    parser.add_argument("--jobs", type=int, default=1, help="mutations run at once, each in its own copy (default 1)")
    parser.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="seconds per mutation's tests")
    parser.add_argument("--baseline", action="store_true", help="first check the unmutated tests pass")
    parser.add_argument("--report", type=Path, help="write the markdown report here (e.g. docs/mutants.md), keeping "
                        "its earlier rows of mutations not run this time")
    args = parser.parse_args(argv)

    names = [mu.name for mu in MUTATIONS]
    if len(set(names)) != len(names):
        raise SystemExit("mutation names repeat")
    unknown = sorted(set(args.only) - set(names))
    if unknown:
        raise SystemExit(f"unknown mutation(s): {', '.join(unknown)} (see --list)")
    selected = [mu for mu in MUTATIONS if not args.only or mu.name in args.only]
    stale = [mu for mu in selected if occurrences(mu) != 1]
    if args.list:
        for mu in selected:
            mark = "STALE " if mu in stale else ""
            print(f"{mark}{mu.name}: {mu.path} -> {' '.join(mu.tests)}")
        print(f"{len(selected)} mutations, {len(stale)} stale")
        return 1 if stale else 0
    for mu in stale:
        print(f"STALE: {mu.name}: the snippet occurs {occurrences(mu)} times in {mu.path}, not once; update it",
              file=sys.stderr)
    results = run_all(selected, max(1, args.jobs), args.timeout, args.baseline)
    if args.report:
        write_report(args.report, results)
    bad = [name for name, r in results.items() if r["outcome"] not in ("caught", "timeout")]
    print(f"{len(selected) - len(bad)} of {len(selected)} caught" + (f"; not caught: {', '.join(bad)}" if bad else ""))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
