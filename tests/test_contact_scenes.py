"""The bundled contact scenes (stack, organ-pair, sheet-fold, bar-fold) on short runs: every frame's
deformed surface checked by the independent float64 intersection checker (0 intersecting triangle
pairs), no failed step, the objects touching, and where they come to rest — the stacked blocks at
the sum of their heights, the folded part above the half it is laid on."""

import numpy as np
import pytest

from frepd.intersections import intersecting_pairs, intersections_by_body
from frepd.scene import SceneSim, load_scene


class Run:
    """A bundled scene stepped on the CPU frame by frame, its surface checked after every frame;
    ``pairs`` holds each frame's largest contact pair count, ``clearance`` its smallest clearance (m)."""

    def __init__(self, name: str):
        self.sim = SceneSim(load_scene(name), "cpu")
        self.rest = self.sim.positions()
        self.pairs: list[int] = []
        self.clearance: list[float] = []

    def frames(self, count: int) -> np.ndarray:
        """Step ``count`` frames (StepFailed would end the test); return the last positions (N×3, m)."""
        triangles = self.sim.model.surface_triangles
        for _ in range(count):
            stats = self.sim.step_frame()
            x = self.sim.positions()
            crossing = intersecting_pairs(x, triangles)
            assert len(crossing) == 0, f"frame {self.sim.frame}: {len(crossing)} intersecting triangle pairs"
            contact = [s.contact for s in stats if s.contact]
            self.pairs.append(max((c["pairs"] for c in contact), default=0))
            self.clearance.append(min((c["min_clearance"] for c in contact), default=np.inf))
            assert all(c["overflows"] == 0 for c in contact)
        return x

    def object(self, x: np.ndarray, index: int) -> np.ndarray:
        """The positions (m) of object ``index`` in x."""
        return x[self.sim.object_ranges[index]]


def rest_height(run: Run, index: int) -> float:
    """The height (m) of object ``index`` at rest (its placement at t = 0)."""
    y = run.object(run.rest, index)[:, 1]
    return float(y.max() - y.min())


@pytest.mark.slow
def test_stack_blocks_rest_at_the_sum_of_their_heights():
    run = Run("stack")
    x = run.frames(14)  # the middle block lands at once; the spot has landed by frame 12
    bottom, middle = rest_height(run, 0), rest_height(run, 1)
    assert abs(run.object(x, 0)[:, 1].max() - bottom) < 2e-3  # the soft bottom block bulges a little
    assert abs(run.object(x, 1)[:, 1].max() - (bottom + middle)) < 1e-3
    spot_low = run.object(x, 2)[:, 1].min()
    assert abs(spot_low - (bottom + middle)) < 3e-3  # the spot stands on the middle block's top
    assert min(run.pairs[-5:]) > 0 and min(run.clearance) > 0


@pytest.mark.slow
def test_organ_pair_squeezed_by_the_tool_stays_apart():
    run = Run("organ-pair")
    resting = run.frames(20)
    pressed = run.frames(20)  # the tool comes down from t = 0.3 s and presses 2 cm from t = 1.2 s
    assert min(run.pairs) > 0 and max(run.pairs[20:]) > max(run.pairs[:20])  # touching, more when pressed
    assert min(run.clearance) > 0  # the drawn free-form surfaces stay apart too
    lower = [run.object(x, 0)[:, 1].max() for x in (resting, pressed)]
    upper = [run.object(x, 1)[:, 1].max() for x in (resting, pressed)]
    assert upper[1] < upper[0] - 0.008  # the upper organ is squeezed down onto the lower one
    assert abs(lower[1] - lower[0]) < 0.01


def sink_depth(x: np.ndarray, folded: np.ndarray, lower: np.ndarray, cell: float) -> tuple[float, int]:
    """How far (m) the folded part (vertex mask) reaches below the top of the lower part (mask)
    where it lies over it, at positions x: the largest (lower part's highest − folded part's lowest
    point) over the square xz cells of side ``cell`` (m) that hold both; and how many cells do."""
    keys = np.floor(x[:, [0, 2]] / cell).astype(np.int64)
    depths = []
    for key in np.unique(keys[folded], axis=0):
        here = np.all(keys == key, axis=1)
        if (here & lower).any():
            depths.append(x[here & lower, 1].max() - x[here & folded, 1].min())
    return float(max(depths, default=np.inf)), len(depths)


def test_bar_fold_lays_the_carried_half_onto_the_other():
    run = Run("bar-fold")
    x = run.frames(44)  # carried over by t = 1.3 s, lying on the lower half from frame 38
    folded, lower = run.rest[:, 0] > 0.2, run.rest[:, 0] < -0.05
    depth, cells = sink_depth(x, folded, lower, 0.02)
    assert depth < 0.0 and cells >= 4  # lying on the lower half, not sunk into it (sunk: ~ its thickness)
    assert max(run.pairs) > 10  # the halves touch (all pairs are self pairs: one body)
    assert abs(x[folded, 0].mean() + 0.07) < 0.05  # the carried part lies over x < 0


@pytest.mark.slow
def test_sheet_fold_lays_the_lifted_half_onto_the_other():
    run = Run("sheet-fold")
    x = run.frames(52)  # laid down by t = 1.3 s, let go at 1.5 s
    folded, lower = run.rest[:, 0] > 0.15, run.rest[:, 0] < -0.05
    depth, cells = sink_depth(x, folded, lower, 0.04)
    assert depth < 0.0 and cells >= 10  # the two layers stay apart
    assert max(run.pairs[-8:]) > 20  # the two halves touch
    assert x[folded, 0].max() < 0.0  # the lifted half lies over the other half


@pytest.mark.slow
def test_a_grabbed_object_pushed_into_another_stays_apart():
    """The viewer's grab (SceneSim.grab_point, as a drag in the browser does): the stack's spot
    grabbed at its top and pushed 5 cm down into the middle block over 10 frames; no frame has a
    triangle pair crossing between two objects, and the spot stays on the block's top. (The stack
    has self-contact off: the grab may fold the spot into itself.)"""
    sim = SceneSim(load_scene("stack"), "cpu", grab_slots=3)
    for _ in range(12):
        sim.step_frame()
    x = sim.positions()
    spot = sim.object_ranges[2]
    top = x[spot][np.argmax(x[spot][:, 1])]
    slot = sim.grab_point(top, top, stiffness=400.0)
    triangles = sim.model.surface_triangles
    bodies = np.zeros(len(triangles), np.int64)
    for b, body in enumerate(sim.model.bodies):
        bodies[body.triangles.start:body.triangles.stop] = b
    for k in range(1, 11):
        sim.move_grab(slot, top - [0.0, 0.005 * k, 0.0])
        sim.step_frame()
        x = sim.positions()
        assert len(intersections_by_body(x, triangles, bodies)[0]) == 0, f"frame {sim.frame}"
    middle_top = x[sim.object_ranges[1]][:, 1].max()
    assert x[spot][:, 1].min() > middle_top - 0.02  # pressed onto the block's top, not through it
    assert x[spot][:, 1].max() < top[1] - 0.004  # the push did move it down (it squashes the soft spot)
