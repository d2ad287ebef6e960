"""The solver on CUDA: agrees with the CPU, captured graphs equal eager launches bit for bit, model
changes after a capture are seen, and runs repeat exactly. Skipped without a CUDA device."""

import numpy as np
import pytest
from conftest import box_tets

import frepd

pytestmark = pytest.mark.gpu


def dropped_box(device, pinned=False):
    rest, tets = box_tets(3, size=(0.4, 0.4, 0.4))
    builder = frepd.ModelBuilder()
    builder.add_solid(rest + [0.0, 0.25, 0.0], tets, frepd.Material(youngs_modulus=5e4, density=500))
    builder.add_ground(0.0, friction=0.5)
    builder.add_attachment([len(rest) - 1], stiffness=20.0)
    if pinned:
        builder.pin([0])
    return builder.finalize(device, "float32"), rest


def run(model, steps=20, **options):
    solver = frepd.PDSolver(model, options.pop("method", "chebyshev"), iterations=32, **options)
    a, b = model.state(), model.state()
    stats = []
    for _ in range(steps):
        stats.append(solver.step(a, b, None, 1 / 60))
        a, b = b, a
    return a.q.numpy(), a.v.numpy(), stats


@pytest.mark.parametrize("method", ["chebyshev", "jacobi", "direct"])
def test_cuda_agrees_with_cpu_within_float32_tolerance(method):
    cpu, _ = dropped_box("cpu")
    gpu, _ = dropped_box("cuda")
    q_cpu, _, s_cpu = run(cpu, method=method)
    q_gpu, _, s_gpu = run(gpu, method=method)
    assert np.abs(q_cpu - q_gpu).max() < 1e-4
    assert s_cpu[-1].iterations == s_gpu[-1].iterations
    assert s_gpu[-1].objective == pytest.approx(s_cpu[-1].objective, rel=1e-3, abs=1e-6)


@pytest.mark.parametrize("tolerance", [None, 1e-3])
def test_graph_equals_eager_bitwise(tolerance):
    model, _ = dropped_box("cuda")
    q_graph, v_graph, s_graph = run(model, tolerance=tolerance, use_graph=True)
    q_eager, v_eager, s_eager = run(model, tolerance=tolerance, use_graph=False)
    assert np.array_equal(q_graph, q_eager) and np.array_equal(v_graph, v_eager)
    assert [s.iterations for s in s_graph] == [s.iterations for s in s_eager]


def test_set_pinned_after_capture_equals_a_fresh_solver():
    model, rest = dropped_box("cuda", pinned=True)
    solver = frepd.PDSolver(model, "chebyshev", iterations=32)
    a, b = model.state(), model.state()
    solver.step(a, b, None, 1 / 60)  # eager: the first time these states come
    solver.step(a, b, None, 1 / 60)  # captures the graph (and replays it)
    assert len(solver.graphs) == 1
    model.set_pinned([1, 2])
    model.set_weights("strain", 3.0 * model.group("strain").weights)
    mine, fresh = model.state(), model.state()
    solver.step(a, mine, None, 1 / 60)
    solver.step(a, mine, None, 1 / 60)  # a new graph for the new model version
    frepd.PDSolver(model, "chebyshev", iterations=32).step(a, fresh, None, 1 / 60)
    assert np.array_equal(mine.q.numpy(), fresh.q.numpy())
    assert len(solver.graphs) == 2  # a new graph for the new model version


def test_two_cuda_runs_are_bitwise_identical():
    first = run(dropped_box("cuda")[0], tolerance=1e-3)
    second = run(dropped_box("cuda")[0], tolerance=1e-3)
    assert np.array_equal(first[0], second[0]) and np.array_equal(first[1], second[1])
    assert [s.objective for s in first[2]] == [s.objective for s in second[2]]
