"""The local step: every constraint group's projection kernel, launched from the one table of
constraint kinds (``frepd.physics.constraints.CONSTRAINT_KINDS``)."""

from __future__ import annotations

import warp as wp

from frepd.physics.constraints import CONSTRAINT_KINDS
from frepd.physics.model import Control, Model
from frepd.precision import kernel_module
from frepd.solvers.pd.launches import RecordedLaunches


class LocalStep:
    """Projects every constraint of ``model`` for an iterate and writes its right-hand-side slots
    and energy (``slots``, ``constraint_energy``). With ``fuse`` (default) a group and its partner
    on the same elements (``ConstraintKind.fused_with``, e.g. strain and volume of one tet) are one
    launch of the fused kernel; without, every group is its own launch."""

    def __init__(self, model: Model, launches: RecordedLaunches, slots: wp.array, constraint_energy: wp.array,
                 fuse: bool = True):
        self.model = model
        self.kernels = kernel_module("constraints", model.precision)
        self.launches = launches
        self.slots = slots
        self.constraint_energy = constraint_energy
        self.fuse = fuse

    def run(self, q_start: wp.array, q: wp.array, control: Control) -> None:
        """Project every constraint at the step's start ``q_start`` plus the iterate ``q`` (its move from
        there; N×3, m), the attachments to the targets in ``control``: writes
        the right-hand-side slots into ``slots`` and each constraint's energy (J) into ``constraint_energy``."""
        m = self.model
        offsets, offset = {}, 0
        for group in m.groups:
            offsets[group.kind] = offset
            offset += group.count
        fused = m.fused_kinds if self.fuse else {}
        partners = set(fused.values())
        for group in m.groups:
            if group.kind in partners:
                continue  # projected by its partner's launch
            kind = CONSTRAINT_KINDS[group.kind]
            named = {"q_start": q_start, "q": q, "attachment_targets": control.attachment_targets}
            partner = fused.get(group.kind)
            if partner is None:
                kernel, names, extra = kind.kernel, kind.inputs, []
            else:
                kernel, names = kind.fused_kernel, kind.fused_inputs
                named.update({f"partner.{k}": v for k, v in m.device_groups[partner].items()})
                extra = [offsets[partner], m.slot_offsets[partner]]
            arrays = m.device_groups[group.kind]
            inputs = [named[n] if n in named else arrays[n] if n in arrays else getattr(self.kernels, n)
                      for n in names]
            self.launches.launch(group.kind, getattr(self.kernels, kernel), group.count,
                                 inputs=[*inputs, offsets[group.kind], m.slot_offsets[group.kind], *extra],
                                 outputs=[self.slots, self.constraint_energy])
