"""``frepd bench contact``: its JSON, and that both the contact and the float64 checker act."""

import json
import math

import numpy as np
import pytest
from conftest import require_extra
from typer.testing import CliRunner

from frepd.bench.contact import build_pile, cloth_grid, run_contact, triangle_bodies, twisted_ends
from frepd.cli import app
from frepd.intersections import intersecting_pairs, smallest_distance

runner = CliRunner()


def _finite(value) -> bool:
    return value is None or (isinstance(value, int | float) and math.isfinite(value))


def test_pile_starts_apart_and_close():
    """The cows start intersection-free (the float64 checker) and within a few mm of each other."""
    model = build_pile(4, True, "cpu", "float32")
    q = model.rest_positions
    assert len(intersecting_pairs(q, model.surface_triangles)) == 0
    distance, _ = smallest_distance(q, model.surface_triangles, triangle_bodies(model), 0.01)
    assert 0.001 - 1e-9 <= distance < 0.005
    assert q[:, 1].min() > 0 and len(model.bodies) == 4


def test_twisted_ends_turn_about_the_long_axis():
    V, F, pinned = cloth_grid(5)
    assert V.shape == (25, 3) and F.shape == (32, 3) and len(pinned) == 10
    # a quarter turn each, in opposite directions, as in Newton's example: the end at y > 0 about
    # -y (x' = -sin(θ) z), the other about +y (x' = sin(θ) z)
    ends = twisted_ends(V, pinned, 1.5, np.pi / 3)
    top, bottom = V[pinned][:, 1] > 0, V[pinned][:, 1] < 0
    assert np.allclose(ends[:, 1], V[pinned][:, 1])
    assert np.allclose(ends[top][:, 0], -V[pinned][top][:, 2]) and np.allclose(ends[top][:, 2], 0, atol=1e-12)
    assert np.allclose(ends[bottom][:, 0], V[pinned][bottom][:, 2])
    assert np.allclose(ends[bottom][:, 2], 0, atol=1e-12)


@pytest.mark.slow
def test_pile_contact_keeps_cows_apart_and_off_lets_them_cross():
    """Two cows, 8 frames: with contact they touch (pairs > 0) and never intersect; without, the
    upper one falls into the lower one (the checker counts intersecting pairs)."""
    doc = run_contact(("pile",), cows=(2,), frames=8)
    on, off = (next(r for r in doc["rows"] if r["contact"] is c) for c in (True, False))
    assert on["max_pairs"] > 0 and on["max_intersections_between"] == on["max_intersections_self"] == 0
    assert on["smallest_distance_m"] > 0 and on["overflows"] == 0
    assert off["final_intersections"] > 0 and off["smallest_distance_m"] == 0.0 and off["max_pairs"] is None
    for row in (on, off):
        assert row["tets"] == 2 * 9621 and row["ms_per_frame"] > 0 and len(row["frames"]) == 9
        assert all(_finite(v) for v in row.values() if not isinstance(v, list | dict | str | bool))


def test_bench_contact_json(tmp_path):
    out = tmp_path / "contact.json"
    result = runner.invoke(app, ["bench", "contact", "--cases", "twist", "--cloth-vertices", "6",
                                 "--twist-frames", "2", "--twist-substeps", "2", "--no-newton", "--json", str(out)])
    assert result.exit_code == 0, result.output
    doc = json.loads(out.read_text())
    assert {"device", "machine", "frepd", "warp", "iterations", "rows", "scaling", "twist"} <= doc.keys()
    assert [(r["solver"], r["contact"]) for r in doc["rows"]] == [("frepd", True), ("frepd", False)]
    for row in doc["rows"]:
        assert row["vertices"] == 36 and row["triangles"] == 50 and len(row["frames"]) == 3
        for key in ("ms_per_frame", "cpu_ms_per_frame", "late_ms_per_frame", "us_per_element_frame",
                    "ns_per_element_iteration", "max_intersections_self", "final_intersections"):
            assert _finite(row[key]) and row[key] is not None, key
    assert doc["rows"][0]["detections_per_frame"] > 0 and doc["rows"][1]["detections_per_frame"] is None
    assert "twist" in result.output and "wrote" in result.output


@pytest.mark.slow
def test_newton_twist_runs_and_is_checked():
    require_extra("newton")
    doc = run_contact(("twist",), cloth_vertices=8, twist_frames=2, twist_substeps=2)
    newton_rows = [r for r in doc["rows"] if r["solver"].startswith("newton")]
    assert [r["contact"] for r in newton_rows] == [True, False] and doc["newton"]
    assert all(r["ms_per_frame"] > 0 and r["final_intersections"] == 0 for r in newton_rows)


@pytest.mark.parametrize("args, words", [
    (["--cows", "two"], "--cows must be comma-separated"),
    (["--cows", "0"], "--cows must be cow counts"),
    (["--cases", "heap"], "--cases must be pile and/or twist"),
    (["--frames", "0"], "must be at least 1"),
])
def test_bad_arguments_exit_2(tmp_path, args, words):
    result = runner.invoke(app, ["bench", "contact", *args, "--json", str(tmp_path / "out.json")])
    assert result.exit_code == 2, result.output
    assert words in " ".join(result.output.split()) and "Traceback" not in result.output
    assert not (tmp_path / "out.json").exists()
