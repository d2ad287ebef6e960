"""Behaviour pinned bit for bit: a short hash of the CPU trajectory of every bundled scene (a few
frames, positions and velocities) and of the standard convergence test's iteration counts.

Refactoring must leave these hashes as they are. A change that is meant to alter the numbers
re-records them (``python tests/test_trajectory_hash.py``) and says why in its commit.

Bits depend on the CPU that Warp compiles its kernels for, so the hashes are compared where
they were recorded (the same processor model and Warp version); elsewhere each trajectory is
compared with the recorded float64 fingerprint (sums of positions and speeds) to 1e-5.
"""

import hashlib
import json
import os
import platform
from pathlib import Path

import numpy as np
import pytest

RECORD = Path(__file__).resolve().parent / "data" / "trajectory_hashes.json"
FRAMES = 3
CONVERGENCE = {"stiffnesses": (1e5,), "iterations": 200}


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _where() -> dict:
    import warp as wp

    return {"cpu": _cpu_model(), "warp": wp.config.version}


def _digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def scene_trajectory(name: str) -> dict:
    """The scene run for FRAMES frames on the CPU: hash and fingerprint of positions and velocities."""
    from frepd.scene import SceneSim, load_scene

    sim = SceneSim(load_scene(name, {"simulation.frames": FRAMES}), device="cpu")
    arrays = []
    for _ in range(FRAMES):
        sim.step_frame()
        q, v = sim.state.positions(), sim.state.velocities()
        arrays += [q, v]
    return {"hash": _digest(*arrays), "position_sum": float(np.sum(arrays[-2])),
            "speed_sum": float(np.linalg.norm(arrays[-1], axis=1).sum())}


def convergence_counts() -> dict:
    """``bench convergence``'s iterations to each energy gap, every global step, on the bundled spot."""
    from frepd.bench.convergence import run_convergence
    spot = Path(__file__).resolve().parents[1] / "src" / "frepd" / "data" / "spot_tets.vtk"
    result = run_convergence(spot, stiffnesses=CONVERGENCE["stiffnesses"], iterations=CONVERGENCE["iterations"])
    counts = {f"{case['stiffness']:g}/{name}": run["iterations_to"]
              for case in result["cases"] for name, run in case["solvers"].items()}
    return {"hash": hashlib.sha256(json.dumps(counts, sort_keys=True).encode()).hexdigest()[:16], "counts": counts}


def _scenes() -> list[str]:
    from frepd.scene import bundled_scenes

    return sorted(bundled_scenes())


def _recorded() -> dict:
    return json.loads(RECORD.read_text())


@pytest.mark.parametrize("name", _scenes())
def test_scene_trajectory_is_unchanged(name):
    recorded = _recorded()
    assert name in recorded["scenes"], f"no recorded trajectory for the bundled scene {name!r}: re-record"
    expected, got = recorded["scenes"][name], scene_trajectory(name)
    if _where() == recorded["where"]:
        assert got["hash"] == expected["hash"], f"{name}: the trajectory's bits changed"
    else:
        assert got["position_sum"] == pytest.approx(expected["position_sum"], rel=1e-5, abs=1e-5)
        assert got["speed_sum"] == pytest.approx(expected["speed_sum"], rel=1e-5, abs=1e-5)


@pytest.mark.slow
def test_convergence_iteration_counts_are_unchanged():
    recorded, got = _recorded()["convergence"], convergence_counts()
    assert got["counts"] == recorded["counts"]
    assert got["hash"] == recorded["hash"]


def record() -> None:
    import warp as wp

    wp.config.quiet = True
    wp.init()
    data = {"where": _where(), "frames": FRAMES,
            "scenes": {name: scene_trajectory(name) for name in _scenes()},
            "convergence": convergence_counts()}
    RECORD.write_text(json.dumps(data, indent=1) + "\n")
    print(f"recorded {RECORD}")


if __name__ == "__main__":
    os.environ.setdefault("FREPD_CACHE_DIR", "")
    record()
