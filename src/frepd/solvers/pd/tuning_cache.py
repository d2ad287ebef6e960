"""Tuned ρ/γ kept on disk, so that a second solver or a second process on the same model and
settings starts at once.

One JSON file per tuning under ``<cache dir>/tuning/<key>.json``; the key is a SHA-256 of
everything the tuned values depend on: the model (its vertex order, rest positions, tets, masses, pins, every
constraint group's vertices, coefficients, weights and projection data, attachment targets at
t = 0, gravity, damping, the colliders' kinds, poses, frictions and mesh geometry), its
precision and device, the solver settings the caller passes (dt, method, budget, delay, guard,
...), this file's FORMAT, the frepd version and the source of the code that computes a tuning
(frepd/solvers, frepd/kernels, frepd/physics: an edited kernel or rule never reads old
values). The cache dir is ``$FREPD_CACHE_DIR``, else ``$XDG_CACHE_HOME/frepd``, else
``~/.cache/frepd``; ``FREPD_CACHE_DIR=""`` turns the cache off. Unreadable or malformed files
are ignored (and replaced by the next store); files are written atomically; a cache that
cannot be written is skipped silently."""

from __future__ import annotations

import functools
import hashlib
import json
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

import frepd
from frepd.errors import FrepdInputError
from frepd.io.atomic import write_json_atomic
from frepd.physics.model import Model
from frepd.solvers.pd.tuning import Tuning

FORMAT = 1  # of the cache files


def cache_dir() -> Path | None:
    """The frepd cache folder (module docstring), or None when FREPD_CACHE_DIR is empty."""
    configured = os.environ.get("FREPD_CACHE_DIR")
    if configured is not None:
        return Path(configured).expanduser() if configured else None
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "frepd"


def _update(digest, value) -> None:
    array = np.ascontiguousarray(value)
    digest.update(f"{array.dtype.str}{array.shape}".encode())
    digest.update(array.tobytes())


def model_digest(model: Model) -> str:
    """SHA-256 (hex) of everything about ``model`` a tuning depends on (module docstring)."""
    digest = hashlib.sha256()
    digest.update(f"{model.precision}|{model.device.alias}|{model.device.name}|{model.damping!r}".encode())
    for value in (model.vertex_order, model.rest_positions, model.tets, model.masses, model.contact_offsets,
                  model.pinned_mask, model.gravity, model.attachment_targets_at(0.0)):
        _update(digest, value)
    for group in model.groups:
        digest.update(group.kind.encode())
        for value in (group.vertices, group.coefficients, group.weights):
            _update(digest, value)
        for name in sorted(group.data):
            digest.update(name.encode())
            _update(digest, group.data[name])
    for array in (model.collider_kinds, model.collider_positions, model.collider_rotations, model.collider_sizes,
                  model.collider_velocities, model.collider_frictions):
        _update(digest, array.numpy())
    for vertices, faces in model._colliders_host["meshes"]:  # mesh colliders' geometry (host copy)
        _update(digest, vertices)
        _update(digest, faces)
    return digest.hexdigest()


@functools.cache
def code_digest() -> str:
    """SHA-256 (hex) of the Python sources the tuned values depend on (module docstring)."""
    digest = hashlib.sha256()
    root = Path(frepd.__file__).parent
    for path in sorted(p for folder in ("solvers", "kernels", "physics") for p in (root / folder).rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def cache_key(model: Model, settings: dict) -> str:
    """Key of a tuning of ``model`` with solver ``settings`` (JSON-serialisable values)."""
    text = json.dumps({"format": FORMAT, "frepd": frepd.__version__, "code": code_digest(), "settings": settings},
                      sort_keys=True)
    return hashlib.sha256(f"{text}|{model_digest(model)}".encode()).hexdigest()


def load(key: str) -> Tuning | None:
    """The stored Tuning of ``key`` (``cached`` set, ``ms`` = time to read it), or None when the
    cache is off, has none, or its file is unreadable or malformed."""
    folder = cache_dir()
    if folder is None:
        return None
    t0 = time.perf_counter()
    try:
        record = json.loads((folder / "tuning" / f"{key}.json").read_text())
        if record.get("format") != FORMAT or record.get("key") != key:
            return None
        tuning = Tuning.from_dict(record["tuning"])
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return None
    tuning.cached, tuning.ms = True, 1e3 * (time.perf_counter() - t0)
    return tuning


def store(key: str, tuning: Tuning) -> None:
    """Write ``tuning`` under ``key`` (atomically; nothing when the cache is off or unwritable)."""
    folder = cache_dir()
    if folder is None:
        return
    try:
        write_json_atomic(folder / "tuning" / f"{key}.json", {"format": FORMAT, "key": key,
                                                             "tuning": tuning.to_dict()})
    except (OSError, FrepdInputError):
        pass  # a cache is an optimisation: a read-only or full disk must not stop a simulation


def cached(model: Model, settings: dict, compute: Callable[[], Tuning]) -> Tuning:
    """The stored tuning for (model, settings), else ``compute()``, stored."""
    key = None if cache_dir() is None else cache_key(model, settings)
    tuning = None if key is None else load(key)
    if tuning is None:
        tuning = compute()
        if key is not None:
            store(key, tuning)
    return tuning
