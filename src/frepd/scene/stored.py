"""A run directory read back (docs/scenes.md): the scene it ran, its objects, and where each
object's particles lie in its states — what ``frepd render RUN`` and ``frepd export RUN`` draw."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from frepd.errors import FrepdInputError
from frepd.geometry.patches import PatchObject
from frepd.scene.schema import Scene


@dataclass(frozen=True)
class StoredRun:
    """The run directory ``path``: its objects' ``names`` and particle ``ranges`` in its states."""

    path: Path
    names: list[str]
    ranges: list[range]

    @property
    def states(self) -> Path:
        """The run's states.npz."""
        return self.path / "states.npz"

    def object_index(self, name: str) -> int:
        """Index of the object called ``name``."""
        if name not in self.names:
            raise FrepdInputError(f"run '{self.path}' has no object '{name}'; its objects: {', '.join(self.names)}")
        return self.names.index(name)

    def scene(self) -> Scene:
        """The validated scene the run ran (its scene.json)."""
        from pydantic import ValidationError

        from frepd.scene.loader import describe

        where = self.path / "scene.json"
        try:
            data = json.loads(where.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise FrepdInputError(f"'{self.path}' has no scene.json, so it is no run frepd wrote; give a run "
                                  "directory that `frepd run` wrote") from None
        except (OSError, ValueError):
            raise FrepdInputError(f"'{where}' cannot be read as JSON; run the scene again") from None
        try:
            return Scene.model_validate(data)
        except ValidationError as exc:
            raise FrepdInputError(describe(exc, str(where))) from None

    def load_object(self, index: int) -> PatchObject:
        """Object ``index`` as the run placed it (world space, at rest): its objects/NAME.frep."""
        from frepd.io.frep_format import load_frep

        obj, _, _ = load_frep(self.path / "objects" / f"{self.names[index]}.frep")
        return obj

    def frames(self, state: Path | None = None) -> np.ndarray:
        """Positions (F×N×3, m) of every particle of the run: its states.npz, or the state file or
        run directory ``state`` holding the same particles."""
        from frepd.io.export import load_states

        count = self.ranges[-1].stop
        source = self.states if state is None else open_run(state).states if state.is_dir() else state
        return load_states(source, count)


def open_run(path: Path) -> StoredRun:
    """The run directory ``path``, checked: it holds a states.npz that names its objects."""
    states = path / "states.npz"
    if not states.is_file():
        raise FrepdInputError(f"'{path}' is not a run directory (it has no states.npz); give a run directory "
                              "that `frepd run` wrote, or an OBJECT.frep")
    try:
        with np.load(states) as data:
            names = [str(n) for n in data["object_names"]]
            ranges = np.asarray(data["object_ranges"], dtype=np.int64).reshape(-1, 2)
    except Exception:  # numpy raises many types for bad files
        raise FrepdInputError(f"'{states}' is not a run's state file (it names no objects and their particle "
                              "ranges); give a run directory that `frepd run` wrote") from None
    if len(ranges) != len(names) or not names:
        raise FrepdInputError(f"'{states}' names {len(names)} objects but holds {len(ranges)} particle ranges; "
                              "it is not a state file frepd run wrote")
    return StoredRun(path, names, [range(int(a), int(b)) for a, b in ranges])
