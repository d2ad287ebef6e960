"""SolverOptions: validation, keywords = an options object, the viewer's method switch keeps every
other setting, and the tuning key changes exactly when a setting the tuning reads changes."""

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import box_tets
from hypothesis import given, settings
from hypothesis import strategies as st

import frepd
from frepd.bench.convergence import DT, stretch_and_twist
from frepd.errors import FrepdInputError
from frepd.physics.surface_contact import ContactSettings
from frepd.scene.schema import Solver
from frepd.solvers.pd import METHODS, SolverOptions
from frepd.solvers.pd.steps import GLOBAL_STEPS
from frepd.solvers.pd.tuning import tuning_inputs
from frepd.solvers.pd.tuning_cache import cache_key
from frepd.viewer.controls import switch_method


def box_model(stiffness=1e4):
    rest, tets = box_tets(3, size=(1.0, 0.6, 0.4))
    builder = frepd.ModelBuilder(gravity=(0, 0, 0))
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    builder.add_solid(rest, tets, frepd.Material(stiffness=stiffness, density=1000))
    return builder.finalize("cpu", "float64"), stretch_and_twist(rest, 1.3, 0.8)


@pytest.mark.parametrize("field, value", [
    ("method", "gauss-seidel"), ("iterations", 0), ("iterations", 2.5), ("iterations", True), ("rho", 1.0),
    ("rho", "fast"), ("gamma", 0.0), ("gamma", 2.0), ("delay", -1), ("guard_window", 0), ("cg_iterations", 0),
    ("tune_iterations", 0), ("check_every", 0), ("tolerance", 1.0), ("tolerance", 0.0), ("tolerance", "1e-3"),
    ("max_iterations", 0), ("anderson", -1),
])
def test_a_bad_value_is_one_sentence(field, value):
    with pytest.raises(FrepdInputError, match=field.replace("method", "global step")) as info:
        SolverOptions(**{field: value})
    assert "\n" not in str(info.value)


def test_unknown_setting_is_refused():
    with pytest.raises(FrepdInputError, match="unknown solver setting"):
        frepd.PDSolver(box_model()[0], "chebyshev", itertions=8)


def test_replace_validates_and_values_are_normalised():
    options = SolverOptions(iterations=np.int64(12), rho=np.float32(0.5))
    assert type(options.iterations) is int and options.rho == 0.5
    with pytest.raises(FrepdInputError):
        dataclasses.replace(options, check_every=0)


def test_keywords_build_the_same_options_and_the_same_step():
    model, deformed = box_model()
    by_keywords = frepd.PDSolver(model, "jacobi", 24, rho=0.0, gamma=0.7, check_every=4, history=True)
    options = SolverOptions(method="jacobi", iterations=24, rho=0.0, gamma=0.7, check_every=4, history=True)
    by_object = frepd.PDSolver(model, options)
    assert by_keywords.options == options == by_object.options
    out = [model.state(), model.state()]
    stats = [s.step(model.state(deformed), o, None, DT) for s, o in zip((by_keywords, by_object), out, strict=True)]
    assert np.array_equal(out[0].q.numpy(), out[1].q.numpy()) and stats[0].energy == stats[1].energy
    assert frepd.PDSolver(model, options, 8).options == dataclasses.replace(options, iterations=8)


def test_scene_solver_section_converts_to_options():
    section = Solver(method="direct", iterations=7, tolerance=1e-3, max_iterations=50, anderson=3, guard=False)
    assert section.options() == SolverOptions(method="direct", iterations=7, tolerance=1e-3, max_iterations=50,
                                              anderson=3, guard=False)
    assert Solver().options() == SolverOptions()


def test_viewer_method_switch_keeps_every_other_setting():
    model, _ = box_model()
    options = SolverOptions(method="chebyshev", iterations=20, tolerance=1e-4, max_iterations=60, anderson=4,
                            delay=3, guard=False, check_every=5, rho=0.9, cg_iterations=7, coarse=False)
    sim = SimpleNamespace(model=model, solver=frepd.PDSolver(model, options))
    sim.solver.set_iterations(33)  # as the viewer's iteration slider does
    switch_method(sim, "jacobi")
    assert sim.solver.method == "jacobi"
    assert sim.solver.options == dataclasses.replace(options, method="jacobi", iterations=33)


# -- the tuning key ------------------------------------------------------------------------
def reference_inputs(o: SolverOptions, shells: bool) -> tuple:
    """What a tuning reads (solvers/pd/tuning.tune) for the step's declared tuning kind."""
    step = GLOBAL_STEPS[o.method]
    kind = step.tuning
    if o.anderson and step.chebyshev:  # Anderson takes the place of the Chebyshev weights: ρ = 0
        kind = {"spectrum": "jacobi", "direct": "none"}.get(kind, kind)
    read = [kind]
    if kind in ("jacobi", "spectrum"):
        read.append(("gamma", o.gamma))
    if kind in ("spectrum", "direct"):
        read.append(("rho", o.rho))
        if o.rho == "auto":
            budget = o.iterations if o.tolerance is None or o.max_iterations is None else o.max_iterations
            read += [budget, o.delay, max(o.iterations, 200) if o.tune_iterations is None else o.tune_iterations]
            if kind == "spectrum":
                read.append(o.coarse and not shells)
    return tuple(read)


options_strategy = st.builds(
    SolverOptions,
    method=st.sampled_from(METHODS), iterations=st.integers(1, 300),
    rho=st.one_of(st.just("auto"), st.sampled_from([0.0, 0.5, 0.99])),
    gamma=st.one_of(st.just("auto"), st.sampled_from([0.5, 1.0, 1.5])), delay=st.integers(0, 3),
    guard=st.booleans(), guard_window=st.integers(1, 3), cg_iterations=st.integers(1, 3),
    tune_iterations=st.one_of(st.none(), st.integers(1, 300)), use_graph=st.booleans(), check_every=st.integers(1, 3),
    tolerance=st.one_of(st.none(), st.just(1e-3)), max_iterations=st.one_of(st.none(), st.integers(1, 300)),
    history=st.booleans(), coarse=st.booleans(), anderson=st.integers(0, 2),
)
FIELD_VALUES = {
    "method": st.sampled_from(METHODS), "iterations": st.integers(1, 300), "rho": st.sampled_from(["auto", 0.0, 0.5]),
    "gamma": st.sampled_from(["auto", 0.5, 1.5]), "delay": st.integers(0, 3), "guard": st.booleans(),
    "guard_window": st.integers(1, 3), "cg_iterations": st.integers(1, 3),
    "tune_iterations": st.one_of(st.none(), st.integers(1, 300)), "use_graph": st.booleans(),
    "check_every": st.integers(1, 3), "tolerance": st.one_of(st.none(), st.just(1e-3)),
    "max_iterations": st.one_of(st.none(), st.integers(1, 300)), "history": st.booleans(), "coarse": st.booleans(),
    "anderson": st.integers(0, 2),
}
assert set(FIELD_VALUES) == {f.name for f in dataclasses.fields(SolverOptions)}  # every field is exercised


@st.composite
def option_pairs(draw):
    a = draw(options_strategy)
    field = draw(st.sampled_from(sorted(FIELD_VALUES)))
    return a, dataclasses.replace(a, **{field: draw(FIELD_VALUES[field])})


@settings(max_examples=400, deadline=None)
@given(pair=option_pairs(), shells=st.booleans(), dt=st.sampled_from([0.01, 0.02]))
def test_tuning_key_changes_exactly_when_a_read_setting_changes(pair, shells, dt):
    a, b = pair
    same_key = tuning_inputs(a, dt, shells) == tuning_inputs(b, dt, shells)
    assert same_key == (reference_inputs(a, shells) == reference_inputs(b, shells))
    assert tuning_inputs(a, dt, shells) != tuning_inputs(a, 2 * dt, shells)


def test_memory_and_disk_keys_come_from_the_same_inputs(tmp_path, monkeypatch):
    monkeypatch.setenv("FREPD_CACHE_DIR", str(tmp_path))
    model, _ = box_model()
    solver = frepd.PDSolver(model, "chebyshev", iterations=16, tune_iterations=20)
    solver.parameters(DT)
    inputs = tuning_inputs(solver.options, DT, shells=False)
    assert list(solver._tunings) == [(model.version, tuple(sorted(inputs.items())))]
    assert [p.stem for p in (tmp_path / "tuning").iterdir()] == [cache_key(model, inputs)]
    solver.guard = False  # not read by the tuning: neither key changes, nothing is tuned again
    assert solver.tuning(DT) is solver._tunings[(model.version, tuple(sorted(inputs.items())))]
