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
MUTATIONS: list[Mutation] = [
    # --- projections (kernels/polar.py, kernels/constraints.py)
    m("polar-volume-fallback-unchanged", K + "polar.py",
      "    U, s, V = svd_proper(G)\n    for _ in range(VOLUME_PROJECTION_NEWTON_STEPS):",
      "    return G\n    U, s, V = svd_proper(G)\n    for _ in range(VOLUME_PROJECTION_NEWTON_STEPS):",
      "test_polar.py", "the badly conditioned volume projection returns G unchanged"),
    m("polar-strain-clamp-upper", K + "polar.py",
      "wp.clamp(s[0], lo, hi), wp.clamp(s[1], lo, hi), wp.clamp(s[2], lo, hi)",
      "wp.clamp(s[0], lo, hi), wp.clamp(s[1], lo, hi), wp.clamp(s[2], lo, lo)",
      "test_polar.py"),
    m("polar-invariants-i2", K + "polar.py", "i2 = s1 * s2 + s2 * s3 + s3 * s1", "i2 = s1 * s2 + s2 * s3 + s3 * s3",
      "test_polar.py"),
    m("polar-svd-sign-not-flipped", K + "polar.py",
      "    if wp.determinant(V) < Real(0.0):\n        V = V * wp.diag(flip)\n        s[k] = -s[k]",
      "    if wp.determinant(V) < Real(0.0):\n        V = V * wp.diag(flip)",
      "test_polar.py"),
    m("polar-volume-newton-sign", K + "polar.py", "k = -excess / symmetric_squared_norm(ad, ao)",
      "k = -excess / symmetric_squared_norm(ad, ao) * Real(0.5)", "test_polar.py",
      "half Newton steps: 20 of them leave the volume off the limit"),
    m("polar-volume-far-target", K + "polar.py", "return polar_rotation(G) * wp.pow(target, Real(1.0 / 3.0))",
      "return polar_rotation(G) * wp.pow(target, Real(1.0 / 2.0))", "test_polar.py"),
    m("polar-membrane-b", K + "polar.py", "b = (t1 - t2) / (s1 - s2)", "b = (t1 - t2) / (s1 + s2)",
      "test_polar.py"),
    # --- the global step's building blocks (kernels/global_step.py: moving to solvers/pd/kernels/)
    # --- Anderson acceleration (kernels/anderson.py: moving to solvers/pd/kernels/)
    # --- patches, field, ray casting, I/O and checkpoints
    m("frep-version-gt", "src/frepd/io/frep_format.py", "if v != FORMAT_VERSION:", "if v > FORMAT_VERSION:",
      "test_validation.py", "version 0 and -1 files load"),
    m("patch-barycentric-sum-dropped", "src/frepd/geometry/patches.py",
      "(np.abs(bary.sum(axis=1) - 1) > 1e-9) | (bary < 0).any(axis=1)", "(bary < 0).any(axis=1)",
      "test_validation.py", "[0.34, 0.34, 0.34] loads"),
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


def write_report(path: Path, mutations: list[Mutation], results: dict[str, dict], seconds: float) -> None:
    counts = {o: sum(r["outcome"] == o for r in results.values()) for o in ("caught", "timeout", "missed", "stale")}
    lines = [
        "# Mutation check",
        "",
        "`tools/mutants.py` makes each of the one-line bugs below in a temporary copy of the repository",
        "and runs the test files named next to it (`pytest -x -q`); every bug must make them fail. Re-run it",
        "after changing the code it covers (`python tools/mutants.py --report docs/mutants.md`, about an",
        "hour on two cores; `--only NAME` for one mutation, `--list` for the list).",
        "",
        f"Last full run: commit {commit_description()}, "
        f"{datetime.datetime.now(datetime.UTC).strftime('%Y-%m-%d %H:%M UTC')}, {seconds / 60:.0f} min.",
        f"**{counts['caught'] + counts['timeout']} of {len(mutations)} caught**"
        f" ({counts['timeout']} by timeout), {counts['missed']} missed, {counts['stale']} stale.",
        "",
        "| mutation | file | change | tests | result | s |",
        "|---|---|---|---|---|---|",
    ]
    for mu in mutations:
        r = results.get(mu.name, {"outcome": "not run", "seconds": 0.0})
        change = f"`{_one_line(mu.original)}` → `{_one_line(mu.replacement)}`"
        tests = ", ".join(t.removeprefix("tests/") for t in mu.tests)
        lines.append(f"| {mu.name} | {mu.path.removeprefix('src/frepd/')} | {change} | {tests} | "
                     f"{r['outcome']} | {r['seconds']:.0f} |")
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
    parser.add_argument("--report", type=Path, help="write the markdown report here (e.g. docs/mutants.md)")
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
    start = time.monotonic()
    results = run_all(selected, max(1, args.jobs), args.timeout, args.baseline)
    seconds = time.monotonic() - start
    if args.report:
        write_report(args.report, selected, results, seconds)
    bad = [name for name, r in results.items() if r["outcome"] not in ("caught", "timeout")]
    print(f"{len(selected) - len(bad)} of {len(selected)} caught" + (f"; not caught: {', '.join(bad)}" if bad else ""))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
