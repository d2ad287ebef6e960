"""Automatic ρ/γ (issue 9): Lanczos bounds of D⁻¹A on the device against scipy, the disk cache
of tuned values (reused only for the same mesh and parameters, corrupt files ignored, off with
FREPD_CACHE_DIR=""), the work budget of the probe runs, and tuned values within 1.3× of the
best hand-picked ρ (float64)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from conftest import box_tets

import frepd
from frepd.bench.convergence import DT, stretch_and_twist
from frepd.physics.surface_contact import ContactSettings
from frepd.solvers import parameters as params
from frepd.solvers.pd import tuning as tuning_rules
from frepd.solvers.pd import tuning_cache


def scipy_spectrum(A: sp.spmatrix) -> tuple[float, float]:
    """Reference (μmin, μmax) of D⁻¹A: scipy's ARPACK on D^-½ A D^-½, μmin by shift-invert."""
    scale = sp.diags(1.0 / np.sqrt(A.diagonal()))
    B = (scale @ A @ scale).tocsc()
    high = spla.eigsh(B, k=1, which="LA", tol=1e-12, return_eigenvectors=False)[0]
    low = spla.eigsh(B, k=1, sigma=0.0, which="LM", tol=1e-12, return_eigenvectors=False)[0]
    return float(low), float(high)


def box_model(stiffness=1e4, n=3, shift=0.0, pin=False, precision="float32", youngs_modulus=None):
    rest, tets = box_tets(n, size=(1.0, 0.6, 0.4))
    rest[0, 0] += shift
    material = (frepd.Material(youngs_modulus=youngs_modulus, poisson_ratio=0.3, density=1000) if youngs_modulus
                else frepd.Material(stiffness=stiffness, density=1000))
    builder = frepd.ModelBuilder(gravity=(0, 0, 0))
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest, tets, material)
    if pin:
        builder.pin(np.flatnonzero(rest[:, 0] < -0.49))
    return builder.finalize("cpu", precision), rest


def test_lanczos_bounds_match_scipy():
    """Free vertices only: pinning a face removes the near-rigid modes and lifts μmin, and both
    bounds still match the reference (a 729-vertex E/ν box, past the dense-solve size)."""
    spectra = {}
    for pin in (False, True):
        model, _ = box_model(n=8, pin=pin, youngs_modulus=1e5)
        free = model.free_indices
        assert len(free) > params.DENSE_SIZE
        low, high = frepd.PDSolver(model, "chebyshev").spectrum(DT)
        ref_low, ref_high = scipy_spectrum(model.system_matrix(DT)[free][:, free])
        assert low == pytest.approx(ref_low, rel=1e-5) and high == pytest.approx(ref_high, rel=1e-6)
        spectra[pin] = low
    assert spectra[True] > 1.5 * spectra[False]


@pytest.mark.slow
def test_dense_and_lanczos_paths_agree():
    model, _ = box_model(n=8)
    free = model.free_indices
    A = model.system_matrix(DT)[free][:, free]
    dense = np.linalg.eigvalsh((sp.diags(1 / np.sqrt(A.diagonal())) @ A @ sp.diags(1 / np.sqrt(A.diagonal())))
                               .toarray())
    low, high = params.jacobi_spectrum(A, "cpu")
    assert low == pytest.approx(dense[0], rel=1e-5) and high == pytest.approx(dense[-1], rel=1e-6)


def test_a_fully_pinned_model_tunes_and_steps(monkeypatch):
    monkeypatch.setenv("FREPD_CACHE_DIR", "")
    model, rest = box_model(n=2)
    model.set_pinned(np.arange(len(rest)))
    solver = frepd.PDSolver(model, "chebyshev", iterations=8)
    assert solver.parameters(DT) == (0.0, 1.0)
    out = model.state()
    assert not solver.step(model.state(), out, None, DT).failed
    assert np.allclose(out.positions(), model.rest_positions, atol=1e-7)  # float32 state


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """An empty disk cache for this test; yields the folder its tuning files go to."""
    monkeypatch.setenv("FREPD_CACHE_DIR", str(tmp_path))
    return tmp_path / "tuning"


def tuned(model, method="chebyshev", dt=DT, iterations=16):
    return frepd.PDSolver(model, method, iterations=iterations).tuning(dt)


def test_cache_is_reused_for_the_same_mesh_and_parameters(cache):
    first = tuned(box_model()[0])
    assert not first.cached and len(list(cache.glob("*.json"))) == 1
    again = tuned(box_model()[0])  # the same model built again, as a second run would
    assert again.cached and (again.rho, again.gamma, again.spectrum) == (first.rho, first.gamma, first.spectrum)
    assert len(list(cache.glob("*.json"))) == 1


def test_a_second_process_reads_the_cache(cache):
    first = tuned(box_model()[0])
    script = ("import sys; import warp; warp.config.quiet = True; sys.path.insert(0, sys.argv[1]); "
              "import test_tuning as t; tuning = t.tuned(t.box_model()[0]); "
              "print(tuning.cached, tuning.rho, tuning.gamma)")
    here = os.path.dirname(__file__)
    out = subprocess.run([sys.executable, "-c", script, here], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": os.pathsep.join([here, *sys.path])})
    assert out.stdout.splitlines()[-1].split() == ["True", repr(first.rho), repr(first.gamma)]


@pytest.mark.parametrize("change", ["mesh", "weight", "pins", "dt", "method", "iterations", "code"])
def test_cache_is_not_reused_after_a_change_the_tuning_depends_on(cache, monkeypatch, change):
    tuned(box_model()[0])
    if change == "code":  # an edited kernel or tuning rule
        monkeypatch.setattr(tuning_cache, "code_digest", lambda: "edited")
    model, rest = box_model(shift=1e-3 if change == "mesh" else 0.0)
    if change == "weight":
        model.set_weights("strain", 1.5 * model.group("strain").weights)
    if change == "pins":
        model.set_pinned([0])
    tuning = tuned(model, method="jacobi" if change == "method" else "chebyshev", dt=DT / 2 if change == "dt" else DT,
                   iterations=24 if change == "iterations" else 16)
    assert not tuning.cached and len(list(cache.glob("*.json"))) == 2


@pytest.mark.parametrize("content", ["", "{not json", "[1, 2]", '{"format": 1}', "wrong key", "bad value"])
def test_corrupt_cache_file_is_ignored_and_rewritten(cache, content):
    first = tuned(box_model()[0])
    (path,) = cache.glob("*.json")
    record = json.loads(path.read_text())
    if content == "wrong key":
        content = json.dumps({**record, "key": "0" * 64})
    elif content == "bad value":
        content = json.dumps({**record, "tuning": {**record["tuning"], "rho": "fast"}})
    path.write_text(content)
    second = tuned(box_model()[0])
    assert not second.cached and (second.rho, second.gamma) == (first.rho, first.gamma)
    assert tuned(box_model()[0]).cached  # the file was written again
    assert [p.name for p in cache.iterdir()] == [path.name]  # no temporary file left behind


def test_empty_cache_dir_turns_the_cache_off(tmp_path, monkeypatch):
    monkeypatch.setenv("FREPD_CACHE_DIR", "")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert tuning_cache.cache_dir() is None
    assert not tuned(box_model()[0]).cached and not tuned(box_model()[0]).cached
    assert not any(tmp_path.iterdir())


def test_cache_dir_defaults_to_the_xdg_user_cache(tmp_path, monkeypatch):
    monkeypatch.delenv("FREPD_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert tuning_cache.cache_dir() == tmp_path / "frepd"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert tuning_cache.cache_dir() == tmp_path / "home" / ".cache" / "frepd"


def test_unwritable_cache_is_skipped(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("FREPD_CACHE_DIR", str(blocker))
    assert not tuned(box_model()[0]).cached


def test_probe_runs_only_within_the_work_budget(cache, monkeypatch):
    """A 162-tet box probes its eight candidates for a 64-iteration step; for 400 iterations
    (400-iteration probes) the runs exceed PROBE_WORK and the spectral rule decides without a
    single probe run."""
    model, _ = box_model()
    small = frepd.PDSolver(model, "chebyshev", iterations=64).tuning(DT)
    assert small.rule == "probes" and len(small.scores) == len(small.candidates) > 1
    monkeypatch.setenv("FREPD_CACHE_DIR", "")
    solver = frepd.PDSolver(model, "chebyshev", iterations=400)
    monkeypatch.setattr(solver, "_probe", lambda *args: pytest.fail("a probe ran past the budget"))
    large = solver.tuning(DT)
    assert large.rule == "spectral" and large.scores == [] and large.gamma == small.gamma
    # the spectral rule by hand (docs/design.md, "Convergence test"), from scipy's spectrum:
    # ρ_lin = (μmax - μmin) / (μmax + μmin), γ = 2 / (μmin + μmax),
    # 1 - ρ = max(0.21 (1 - ρ_lin)^0.62, √2 (1 - ρ_lin)), at most the horizon cap 1 - 10 / K²
    mu_min, mu_max = scipy_spectrum(model.system_matrix(DT)[model.free_indices][:, model.free_indices])
    rho_lin = (mu_max - mu_min) / (mu_max + mu_min)
    expected = min(1 - 0.21 * (1 - rho_lin) ** 0.62, 1 - 2**0.5 * (1 - rho_lin), 1 - 10 / 400**2)
    assert large.rho == pytest.approx(expected, rel=1e-6) and large.rho <= rho_lin
    assert large.gamma == pytest.approx(2 / (mu_min + mu_max), rel=1e-5)


def test_spectral_rule_and_horizon_cap_by_hand():
    """The numbers of the rule worked out by hand: ρ_lin = 0.99 gives 1 - √2 · 0.01 = 0.98586 (the fit
    0.21 · 0.01^0.62 = 0.01208 damps less); ρ_lin = 0.9999 gives the fit, 1 - 0.21 · 1e-4^0.62 =
    0.999305; the cap is 1 - 10/K² without colliders (K = 100: 0.999) and 1 - 1/K with them (0.99)."""
    assert tuning_rules.spectral_rho(0.99) == pytest.approx(0.985858, abs=1e-6)
    assert tuning_rules.spectral_rho(0.9999) == pytest.approx(0.999305, abs=1e-6)
    assert tuning_rules.spectral_rho(1.0) == 1.0
    assert tuning_rules.horizon_cap(100, contact=False) == pytest.approx(0.999, abs=1e-15)
    assert tuning_rules.horizon_cap(100, contact=True) == pytest.approx(0.99, abs=1e-15)
    assert tuning_rules.horizon_cap(2, contact=False) == 0.0


def iterations_to(model, deformed, rho, gamma, e_star, tol=1e-3, iterations=400):
    stats = frepd.PDSolver(model, "chebyshev", iterations=iterations, rho=rho, gamma=gamma, check_every=1,
                           history=True, guard=False).step(model.state(deformed), model.state(), None, DT)
    gap = (np.asarray(stats.energy) - e_star) / (stats.energy[0] - e_star)
    hit = np.flatnonzero(gap < tol)
    return int(hit[0]) if hit.size else np.inf


@pytest.mark.slow
@pytest.mark.parametrize("rule", ["probes", "spectral"])
@pytest.mark.parametrize("youngs_modulus", [None, 1e5])
def test_tuned_rho_is_within_1_3x_of_the_best_hand_picked(cache, monkeypatch, youngs_modulus, rule):
    """Iterations to a 1e-3 energy gap (standard convergence test, 400-iteration budget, float64): the
    automatic ρ/γ (probe runs, or the spectral rule that large models take) against the best of
    15 hand-picked ρ = 1 − 2^j (1 − ρ_lin), j = 0 … 3.5."""
    model, rest = box_model(stiffness=1e5, n=4, precision="float64", youngs_modulus=youngs_modulus)
    deformed = stretch_and_twist(rest)
    e_star = frepd.PDSolver(model, "direct", iterations=200).step(model.state(deformed), model.state(), None,
                                                                     DT).objective
    monkeypatch.setattr(tuning_rules, "PROBE_WORK", np.inf if rule == "probes" else 0.0)
    auto = tuned(model, iterations=400)
    assert auto.rule == rule
    rho_lin = params.linear_optimum(*auto.spectrum)[0]
    best = min(iterations_to(model, deformed, 1 - 2.0**j * (1 - rho_lin), auto.gamma, e_star)
               for j in np.arange(0, 3.75, 0.25))
    assert best < 400
    assert iterations_to(model, deformed, auto.rho, auto.gamma, e_star) <= 1.3 * best


def test_the_direct_steps_decay_rate_ignores_the_rounding_floor():
    """ρ of direct+chebyshev is the direct step's gradient decay rate: measured before the probe's
    gradient norm reaches its rounding floor (a tail at the floor gave ρ = 0.9999 on spot at
    s = 1e6 and 112 iterations to a 1e-4 energy gap instead of 17)."""
    k = np.arange(400)
    clean = 0.93 ** k
    assert tuning_rules.decay_rate(clean) == pytest.approx(0.93, rel=1e-12)
    floored = np.maximum(clean, 2e-5) * (1 + 0.3 * np.random.default_rng(0).uniform(size=k.size) * (clean < 2e-5))
    assert tuning_rules.decay_rate(floored) == pytest.approx(0.93, rel=1e-9)
    # a slow start and a faster tail: the rate of the last span before the floor
    two_phase = np.where(k < 50, 0.99 ** k, 0.99**50 * 0.8 ** (k - 50))
    assert tuning_rules.decay_rate(two_phase) == pytest.approx(0.8, rel=1e-9)
    for slow in (0.995, 0.999):  # never near a floor in 400 iterations: the last span's rate
        assert tuning_rules.decay_rate(slow**k) == pytest.approx(slow, rel=1e-12)
    assert tuning_rules.decay_rate(np.r_[1.0, 0.1, 0.0, 0.0]) == 0.0
    assert tuning_rules.decay_rate(np.array([1.0, np.nan, 0.5])) == 0.9
    chosen = tuning_rules.tune("direct", lambda r, g, m: (np.zeros(1), floored), lambda: (0, 1), "auto", "auto",
                               64, 1e9, False)
    assert chosen.rho == pytest.approx(0.93, rel=1e-9) and chosen.rule == "spectral"


def test_direct_chebyshev_takes_rho_from_the_direct_steps_decay(cache):
    """direct+chebyshev tunes ρ (γ = 1): one probe of the direct step, its gradient decay rate
    among the candidates, so 0 < ρ < 1; plain direct takes ρ = 0, γ = 1."""
    model, _ = box_model(stiffness=1e5, precision="float64")
    tuning = tuned(model, "direct+chebyshev", iterations=64)
    assert tuning.gamma == 1.0 and 0.0 < tuning.rho < 1.0
    assert frepd.PDSolver(model, "direct", iterations=64).parameters(DT) == (0.0, 1.0)
