"""Recorded kernel launches and the bounded cache of captured CUDA graphs."""

from __future__ import annotations

import threading
from collections import OrderedDict

import warp as wp

# Held while a graph is captured. Warp's capture state is global to the process, so an array
# allocated or a kernel launched by another thread during a capture would be recorded into the
# graph (and replayed with it); code that runs Warp work on a second thread (the viewer's
# tessellation) holds this lock around that work.
CAPTURE_LOCK = threading.Lock()


class RecordedLaunches:
    """wp.launch through recorded commands: an iteration's launches repeat with few arguments
    changed, and setting only those costs far less on the CPU than a fresh launch."""

    def __init__(self, device):
        self.device = device
        self._commands: dict[str, tuple] = {}

    def launch(self, key: str, kernel, dim, inputs: list, outputs: list, block_dim: int | None = None) -> None:
        """wp.launch of ``kernel`` over ``dim`` threads with ``inputs`` then ``outputs`` (``block_dim`` None:
        Warp's default): the first launch under ``key`` records the command, later ones reset only the arguments
        that changed and launch it again."""
        args = [*inputs, *outputs]
        entry = self._commands.get(key)
        if entry is None:
            cmd = wp.launch(kernel, dim, inputs=inputs, outputs=outputs, device=self.device, record_cmd=True,
                            block_dim=block_dim)
            entry = self._commands[key] = (cmd, args)
        else:
            cmd, last = entry
            for i, (new, old) in enumerate(zip(args, last, strict=True)):
                arrays = isinstance(new, wp.array) or isinstance(old, wp.array)
                if new is not old and (arrays or new != old):
                    cmd.set_param_at_index(i, new)
                    last[i] = new
        entry[0].launch()


class GraphCache:
    """Captured CUDA graphs by key, least recently used first out beyond ``capacity``, and the
    keys seen without a graph (as many)."""

    def __init__(self, capacity: int = 8):
        self.capacity = capacity
        self._graphs: OrderedDict = OrderedDict()
        self._seen: OrderedDict = OrderedDict()

    def _remember(self, entries: OrderedDict, key, value) -> None:
        """entries[key] = value as the most recent entry; the oldest beyond ``capacity`` go."""
        entries[key] = value
        entries.move_to_end(key)
        while len(entries) > self.capacity:
            entries.popitem(last=False)

    def seen_before(self, key) -> bool:
        """Whether ``key`` was passed here before; notes it (the least recently noted beyond
        ``capacity`` are forgotten)."""
        known = key in self._seen
        self._remember(self._seen, key, None)
        return known

    def get(self, key):
        """The graph captured under ``key`` (now the most recently used), or None."""
        graph = self._graphs.get(key)
        if graph is not None:
            self._graphs.move_to_end(key)
        return graph

    def put(self, key, graph) -> None:
        """Keep ``graph`` under ``key`` as the most recently used, dropping the oldest beyond ``capacity``."""
        self._remember(self._graphs, key, graph)

    def clear(self) -> None:
        """Forget every graph and every key seen."""
        self._graphs.clear()
        self._seen.clear()

    def __len__(self) -> int:
        return len(self._graphs)
