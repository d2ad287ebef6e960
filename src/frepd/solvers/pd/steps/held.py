"""Which vertices a reduced global step eliminates: the pinned ones and those held by contact.
The set changes while objects touch down or lift off, so its matrices are cached per set."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable

import numpy as np
import warp as wp

from frepd.physics.model import Model


class HeldSetCache:
    """What ``build(model, dt, held_mask)`` returns, for the last ``capacity`` (version, dt, held
    set) combinations."""

    def __init__(self, build: Callable[[Model, float, np.ndarray], object], capacity: int = 8):
        self.build = build
        self.capacity = capacity
        self._entries: OrderedDict = OrderedDict()

    def get(self, model: Model, dt: float, contact_state: wp.array | None):
        """What ``build`` returns for ``model`` and steps of ``dt`` s with the pinned vertices held, and those
        with ``contact_state`` > 0 when given and the model has colliders; built on first use, the least
        recently used beyond ``capacity`` dropped."""
        held = model.internal_pinned_mask  # a fresh array, in the device arrays' order
        if contact_state is not None and model.collider_count:
            held |= contact_state.numpy() > 0
        key = (model.version, dt, np.packbits(held).tobytes())
        entry = self._entries.get(key)
        if entry is None:
            entry = self._entries[key] = self.build(model, dt, held)
            while len(self._entries) > self.capacity:
                self._entries.popitem(last=False)
        self._entries.move_to_end(key)
        return entry
