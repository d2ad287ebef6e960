"""``frepd bench viewer``: the viewer's simulation thread and tessellation thread on a scene,
unpaced and without a browser, for a number of frames: frames per second of both together and
the milliseconds each spends per frame (wall clock and thread CPU time), with the machine's
load average before and after, since the two threads share the machine's cores with anything
else that runs."""

from __future__ import annotations

import os
import time

import numpy as np

from frepd.bench import machine_description
from frepd.geometry.field import PatchField
from frepd.geometry.tessellate import Tessellator
from frepd.scene import SceneSim, load_scene
from frepd.viewer.loop import measure_rate

KERNEL_REPEATS = 5


def kernel_tessellation_ms(sim: SceneSim, level: int, device: str) -> float:
    """Median ms of one full :class:`Tessellator` pass (root search per sample, float32 field)
    of every object at the simulation's current positions: what the viewer's per-frame
    tessellation cost before it kept the rest-space samples."""
    q = sim.positions()
    tessellators = [(Tessellator(PatchField(obj, device), level), r) for obj, r in zip(sim.objects, sim.object_ranges,
                                                                                          strict=True)]
    times = []
    for _ in range(KERNEL_REPEATS + 1):  # the first loads the kernels
        start = time.perf_counter()
        for tessellator, r in tessellators:
            tessellator.mesh(q[r.start:r.stop])
        times.append(1e3 * (time.perf_counter() - start))
    return float(np.median(times[1:]))


def run_viewer_bench(scene: str, level: int = 8, frames: int = 150, device: str = "cpu") -> dict:
    """Build ``scene`` as ``frepd view`` does, run ``frames`` simulated frames with tessellation
    at ``level`` on the viewer's two threads (:func:`frepd.viewer.loop.measure_rate`, after one
    warm-up frame that loads kernels and tunes ρ/γ) and return its numbers plus the scene,
    device, machine, load averages (1, 5, 15 min) before and after, and the ms of the former
    per-frame kernel tessellation at the final state for comparison."""
    sim = SceneSim(load_scene(scene), device=device, grab_slots=8)
    load_before = os.getloadavg()
    result = measure_rate(sim, level, device=device, frames=frames)
    result.update(scene=scene, device=device, machine=machine_description(), frames=frames,
                  load_before=list(load_before), load_after=list(os.getloadavg()),
                  kernel_tessellation_ms=kernel_tessellation_ms(sim, level, device))
    return result
