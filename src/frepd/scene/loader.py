"""Reading scene files: TOML, bundled names, dotted overrides, and pydantic errors turned into
one sentence that names the file, the key path and what is expected."""

from __future__ import annotations

import tomllib
import types
import typing
from importlib import resources
from pathlib import Path

from pydantic import BaseModel, ValidationError

from frepd.errors import FrepdInputError, not_utf8
from frepd.scene.objects import BUNDLED_OBJECTS
from frepd.scene.schema import Scene

SCENE_DIR = Path(str(resources.files("frepd") / "data" / "scenes"))


def bundled_scenes() -> dict[str, str]:
    """Bundled scene names → their one-line descriptions, sorted by name."""
    out = {}
    for path in sorted(SCENE_DIR.glob("*.toml")):
        with open(path, "rb") as f:
            out[path.stem] = str(tomllib.load(f).get("description", ""))
    return out


def scene_path(source: str | Path) -> Path:
    """The file of ``source``: an existing path, or a bundled scene name."""
    p = Path(source)
    if p.is_file():
        return p
    bundled = SCENE_DIR / f"{source}.toml"
    if p.suffix == "" and bundled.is_file():
        return bundled
    if p.exists():
        raise FrepdInputError(f"scene '{p}' is a folder; give a .toml scene file or a bundled scene name")
    names = ", ".join(bundled_scenes())
    raise FrepdInputError(f"scene file '{p}' does not exist and is not a bundled scene ({names})")


def parse_value(text: str):
    """A command-line override value as TOML (numbers, booleans, arrays, quoted strings); other
    text stays a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(data: dict, overrides: dict[str, object], where: str) -> None:
    """Set dotted key paths (``objects.0.material.density``) in the raw TOML data in place."""
    for dotted, value in overrides.items():
        parts = dotted.split(".")
        node = data
        for i, part in enumerate(parts):
            last = i == len(parts) - 1
            if isinstance(node, list):
                if not part.isdigit() or int(part) >= len(node):
                    raise FrepdInputError(f"{where}: override '{dotted}': '{'.'.join(parts[:i])}' has {len(node)} "
                                          f"entries, so '{part}' is no index of it")
                part = int(part)
            elif not isinstance(node, dict):
                raise FrepdInputError(f"{where}: override '{dotted}': '{'.'.join(parts[:i])}' is a value, not a table")
            if last:
                node[part] = value
            else:
                if isinstance(node, dict) and part not in node:
                    node[part] = {}
                node = node[part]


def load_scene(source: str | Path, overrides: dict[str, object] | None = None) -> Scene:
    """Load and validate a scene: ``source`` is a .toml path or a bundled scene name;
    ``overrides`` maps dotted key paths to values, applied before validation.

    Raises FrepdInputError naming the file, the key path and what is expected."""
    path = scene_path(source)
    where = str(source) if path.parent == SCENE_DIR else str(path)
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise FrepdInputError(f"{where}: not valid TOML ({exc}); fix the syntax") from None
    except UnicodeDecodeError as exc:
        raise FrepdInputError(f"{where} {not_utf8(exc)}; a scene file is TOML text") from None
    apply_overrides(data, overrides or {}, where)
    try:
        scene = Scene.model_validate(data)
    except ValidationError as exc:
        raise FrepdInputError(describe(exc, where)) from None
    scene._path = path.resolve()
    scene._base_dir = path.resolve().parent
    for i, obj in enumerate(scene.objects):
        _check_source(obj.source, scene.base_dir, where, f"objects.{i}.source", bundled=True)
    for i, collider in enumerate(scene.colliders):
        if collider.kind == "mesh":
            _check_source(collider.source, scene.base_dir, where, f"colliders.{i}.source", bundled=False)
    return scene


def _check_source(source: str, base: Path, where: str, key: str, bundled: bool) -> None:
    if bundled and source in BUNDLED_OBJECTS:
        return
    p = Path(source) if Path(source).is_absolute() else base / source
    if p.is_dir():
        raise FrepdInputError(f"{where}: {key}: '{source}' is a folder (paths are relative to {base}); give a mesh "
                              "or .frep file")
    if not p.is_file():
        also = f", nor a bundled object ({', '.join(BUNDLED_OBJECTS)})" if bundled else ""
        raise FrepdInputError(f"{where}: {key}: file '{source}' does not exist (paths are relative to {base}){also}")


# -- error messages -------------------------------------------------------------------------
def _unwrap(tp):
    """Strip Annotated / Optional layers; returns the remaining type or union members."""
    while typing.get_origin(tp) is typing.Annotated:
        tp = typing.get_args(tp)[0]
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        members = [_unwrap(a) for a in typing.get_args(tp) if a is not type(None)]
        return members[0] if len(members) == 1 else tuple(members)
    return tp


def _model_of(tp, tag=None):
    """The pydantic model class of a field type; for a union of models, the one whose ``kind``
    literal equals ``tag``."""
    tp = _unwrap(tp)
    candidates = tp if isinstance(tp, tuple) else (tp,)
    models = [c for c in candidates if isinstance(c, type) and issubclass(c, BaseModel)]
    if tag is not None:
        for m in models:
            kind = m.model_fields.get("kind")
            if kind is not None and tag in typing.get_args(kind.annotation):
                return m
        return None
    return models[0] if len(models) == 1 else None


def _item_of(tp):
    tp = _unwrap(tp)
    for c in tp if isinstance(tp, tuple) else (tp,):
        if typing.get_origin(c) is list:
            return typing.get_args(c)[0]
    return tp


def key_path(loc: tuple) -> tuple[str, str]:
    """(dotted key path of a pydantic error location, the field's description) — union tags
    that pydantic adds to locations are dropped."""
    keys, node, description = [], Scene, ""
    for element in loc:
        if isinstance(element, int):
            keys.append(str(element))
            node = _item_of(node)
            continue
        model = _model_of(node)
        if model is not None and element in model.model_fields:
            keys.append(element)
            info = model.model_fields[element]
            node, description = info.annotation, info.description or ""
            continue
        chosen = _model_of(node, element)  # a discriminated union's tag selects the member
        if chosen is not None:
            node = chosen
    return ".".join(keys), description


def describe(exc: ValidationError, where: str) -> str:
    """One sentence for the first problem of a ValidationError: file, key path, what is wrong
    and what is expected."""
    errors = exc.errors(include_url=False)
    path, description = key_path(errors[0]["loc"])
    same = [e for e in errors if key_path(e["loc"])[0] == path]
    messages = list(dict.fromkeys(e["msg"].replace("Value error, ", "") for e in same))
    first = errors[0]
    if first["type"] == "missing":
        text = "missing key"
    else:
        text = " or ".join(m[0].lower() + m[1:] for m in messages)
        if first["type"] not in ("unknown_key", "value_error") and not isinstance(first["input"], dict):
            text += f", got {first['input']!r}"
    expected = f" (expected: {description[0].lower() + description[1:].rstrip('.')})" if description else ""
    return f"{where}: {path or 'top level'}: {text}{expected}"
