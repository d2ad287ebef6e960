"""The local step: every constraint group's projection kernel, launched from the one table of
constraint kinds (``frepd.physics.model.CONSTRAINT_KINDS``)."""

from __future__ import annotations

import warp as wp

from frepd.physics.model import CONSTRAINT_KINDS, Control, Model
from frepd.precision import kernel_module
from frepd.solvers.pd.launches import RecordedLaunches


class LocalStep:
    """Projects every constraint of ``model`` for an iterate and writes its right-hand-side slots
    and energy (``slots``, ``constraint_energy``)."""

    def __init__(self, model: Model, launches: RecordedLaunches, slots: wp.array, constraint_energy: wp.array):
        self.model = model
        self.kernels = kernel_module("constraints", model.precision)
        self.launches = launches
        self.slots = slots
        self.constraint_energy = constraint_energy

    def run(self, q: wp.array, control: Control) -> None:
        m = self.model
        offset = 0
        for group in m.groups:
            kind = CONSTRAINT_KINDS[group.kind]
            arrays = m.device_groups[group.kind]
            named = {"q": q, "attachment_targets": control.attachment_targets}
            inputs = [named[n] if n in named else arrays[n] if n in arrays else getattr(self.kernels, n)
                      for n in kind.inputs]
            self.launches.launch(group.kind, getattr(self.kernels, kind.kernel), group.count,
                                 inputs=[*inputs, offset, m.slot_offsets[group.kind]],
                                 outputs=[self.slots, self.constraint_energy])
            offset += group.count
