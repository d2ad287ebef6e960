"""Sweep files: a base scene, overrides of its keys by dotted path, and the outputs to keep.

A sweep file is TOML (see docs/sweeps.md)::

    scene = "beam-twist"          # a scene path (relative to this file) or a bundled name
    [set]                         # applied to every variant
    "simulation.frames" = 3
    [product]                     # every combination
    "solver.iterations" = [16, 64]
    [zip]                         # varied together, same length
    [keep]
    video = false

:func:`load_sweep` validates it (pydantic v2; unknown keys are errors with a suggestion) and
:func:`expand` turns it into the list of variants, each with a stable identity."""

from __future__ import annotations

import datetime
import difflib
import hashlib
import itertools
import json
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, field_validator, model_validator

from frepd.errors import FrepdInputError, not_utf8

# One segment of a dotted key path: a TOML key or a list index ("objects.0.material.density").
_SEGMENT = re.compile(r"[A-Za-z_][A-Za-z0-9_-]*|[0-9]+")
_SCALAR = (bool, int, float, str)


class Keep(BaseModel):
    """Which outputs of ``frepd run`` each variant's run directory keeps (the summary and the
    per-frame statistics are always kept)."""

    model_config = ConfigDict(extra="forbid")
    states: bool = Field(True, description="states.npz and the restart checkpoints")
    video: bool = Field(True, description="video.mp4 and the snapshot images")
    meshes: bool = Field(True, description="the simulated objects (.frep and meshes)")


class SweepSpec(BaseModel):
    """A validated sweep file. ``fixed`` is the ``[set]`` table, ``zipped`` the ``[zip]`` table;
    every table maps a dotted scene key path to a value (``[set]``) or a list of values."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)
    scene: str = Field(min_length=1, description="a scene file (relative to the sweep file) or a bundled name")
    fixed: dict[str, Any] = Field(default_factory=dict, alias="set", description="overrides of every variant")
    product: dict[str, list[Any]] = Field(default_factory=dict, description="every combination of these values")
    zipped: dict[str, list[Any]] = Field(default_factory=dict, alias="zip", description="lists varied together")
    keep: Keep = Field(default_factory=Keep)
    _path: Path | None = PrivateAttr(default=None)

    @model_validator(mode="before")
    @classmethod
    def _flatten_tables(cls, data: Any) -> Any:
        """``solver.iterations = [16, 64]`` written without quotes is a nested TOML table: flatten
        it to the dotted key ``"solver.iterations"`` (a dict value means a sub-table)."""
        if not isinstance(data, dict):
            return data
        data = dict(data)
        for table in ("set", "product", "zip"):
            if isinstance(data.get(table), dict):
                data[table] = _flatten(data[table])
        return data

    @field_validator("fixed", "product", "zipped", mode="after")
    @classmethod
    def _check_keys(cls, table: dict[str, Any]) -> dict[str, Any]:
        for key in table:
            if not all(_SEGMENT.fullmatch(segment) for segment in key.split(".")):
                raise ValueError(f"'{key}' is not a dotted scene key path such as \"solver.iterations\" or "
                                 "\"objects.0.material.youngs_modulus\"")
        return table

    @field_validator("fixed", "product", "zipped", mode="after")
    @classmethod
    def _check_values(cls, table: dict[str, Any]) -> dict[str, Any]:
        for key, value in table.items():
            if "datetime" in _canonical_kinds(value):
                raise ValueError(f"'{key}' holds a date or time; scene values are numbers, text, booleans and lists")
        return table

    @field_validator("product", "zipped", mode="after")
    @classmethod
    def _check_value_lists(cls, table: dict[str, list[Any]]) -> dict[str, list[Any]]:
        for key, values in table.items():
            if not values:
                raise ValueError(f"'{key}' has an empty list; give at least one value")
            kinds = {_kind(v) for v in values}
            if len(kinds) > 1:
                raise ValueError(f"'{key}' mixes {' and '.join(sorted(kinds))} values; use one type per key")
        return table

    @field_validator("product", mode="after")
    @classmethod
    def _check_unique(cls, table: dict[str, list[Any]]) -> dict[str, list[Any]]:
        for key, values in table.items():
            if len({_canonical(v) for v in values}) < len(values):
                raise ValueError(f"'{key}' repeats a value; list every value once")
        return table

    @model_validator(mode="after")
    def _check_tables(self) -> SweepSpec:
        lengths = {key: len(values) for key, values in self.zipped.items()}
        if len(set(lengths.values())) > 1:
            detail = ", ".join(f"'{k}' has {n}" for k, n in lengths.items())
            raise ValueError(f"[zip] lists must have the same length ({detail})")
        seen: dict[str, str] = {}
        for table, keys in (("set", self.fixed), ("product", self.product), ("zip", self.zipped)):
            for key in keys:
                if key in seen:
                    raise ValueError(f"'{key}' is in both [{seen[key]}] and [{table}]; give each key in one table")
                seen[key] = table
        return self

    @property
    def path(self) -> Path | None:
        """The sweep file this was read from (None when built in code)."""
        return self._path

    @property
    def swept_keys(self) -> list[str]:
        """The keys that vary between variants ([product] then [zip], in file order)."""
        return [*self.product, *self.zipped]

    def scene_source(self) -> str | Path:
        """The base scene: a bundled scene name (no folder, no suffix) as it is, else a Path
        relative to the sweep file."""
        if "/" not in self.scene and "\\" not in self.scene and not Path(self.scene).suffix:
            return self.scene
        path = Path(self.scene)
        if not path.is_absolute() and self._path is not None:
            path = self._path.parent / path
        if not path.is_file():
            where = self._path if self._path is not None else "sweep"
            raise FrepdInputError(f"{where}: key 'scene': the scene file {path} does not exist; "
                                  "give a path relative to the sweep file or a bundled scene name")
        return path


@dataclass(frozen=True)
class Variant:
    """One run of a sweep: its position in the expansion, the scene overrides (dotted key path
    -> value; [set] then [product] then [zip]) and ``id``, a stable hash of scene and overrides."""

    index: int
    overrides: dict[str, Any]
    id: str


def load_sweep(path: str | Path) -> SweepSpec:
    """Read and validate the sweep file ``path``. Raises FrepdInputError naming the file, the key
    and what to do (an unknown key comes with the nearest known one)."""
    path = Path(path)
    if not path.is_file():
        raise FrepdInputError(f"sweep file {path} does not exist; give the path of a .toml sweep file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise FrepdInputError(f"{path}: not valid TOML ({exc}); fix the syntax") from None
    except UnicodeDecodeError as exc:
        raise FrepdInputError(f"{path} {not_utf8(exc)}; a sweep file is TOML text") from None
    spec = parse_sweep(data, source=path)
    spec._path = path.resolve()
    return spec


def parse_sweep(data: dict[str, Any], source: str | Path = "sweep") -> SweepSpec:
    """Validate already-parsed sweep data; errors name ``source`` and the key."""
    try:
        return SweepSpec.model_validate(data)
    except ValidationError as exc:
        raise FrepdInputError(_describe(exc.errors()[0], source)) from None


def expand(spec: SweepSpec) -> list[Variant]:
    """Every variant of ``spec``: the Cartesian product of the [product] lists, each combined with
    every row of the [zip] lists (product outer, zip inner); [set] goes into all of them. No
    [product] and no [zip] gives one variant."""
    product_keys, zip_keys = list(spec.product), list(spec.zipped)
    zip_rows = list(zip(*spec.zipped.values(), strict=True)) if zip_keys else [()]
    variants = []
    for index, (combo, row) in enumerate(itertools.product(itertools.product(*spec.product.values()), zip_rows)):
        overrides = {**spec.fixed, **dict(zip(product_keys, combo, strict=True)),
                     **dict(zip(zip_keys, row, strict=True))}
        variants.append(Variant(index, overrides, variant_id(spec.scene, overrides)))
    duplicates = len(variants) - len({v.id for v in variants})
    if duplicates:
        raise FrepdInputError(f"{spec.path or 'sweep'}: key 'zip': {duplicates} variant(s) repeat another one; "
                              "make every [zip] row different")
    return variants


def variant_id(scene: str, overrides: dict[str, Any]) -> str:
    """12 hex digits of the SHA-256 of the scene reference and the overrides (key order does not
    matter): the same variant gets the same id in every sweep, on every machine."""
    text = json.dumps({"scene": scene, "overrides": overrides}, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _flatten(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in table.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{name}."))
        else:
            flat[name] = value
    return flat


def _kind(value: Any) -> str:
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int | float):
        return "number"
    return "text" if isinstance(value, str) else type(value).__name__


def _canonical_kinds(value: Any) -> set[str]:
    """The kinds of every value nested in ``value`` ("datetime" for TOML dates and times)."""
    if isinstance(value, list):
        return set().union(*map(_canonical_kinds, value)) if value else set()
    if isinstance(value, dict):
        return _canonical_kinds(list(value.values()))
    return {"datetime" if isinstance(value, datetime.date | datetime.time) else _kind(value)}


def _canonical(value: Any) -> str:
    return json.dumps(value, sort_keys=True, default=str)


def _key_name(loc: tuple) -> str:
    """('product', 'solver.iterations', 1) -> product."solver.iterations"[1] (TOML-like)."""
    text = ""
    for part in loc:
        if isinstance(part, int):
            text += f"[{part}]"
        else:
            part = f'"{part}"' if "." in part else part
            text += f".{part}" if text else part
    return text


def _describe(error: dict, source: str | Path) -> str:
    loc = tuple(p for p in error["loc"] if p not in ("function-after", "function-before"))
    if error["type"] == "extra_forbidden":
        known = _known_keys(loc[:-1])
        close = difflib.get_close_matches(str(loc[-1]), known, n=1)
        hint = f"did you mean '{close[0]}'?" if close else f"known keys: {', '.join(known)}"
        return f"{source}: unknown key '{_key_name(loc)}'; {hint}"
    message = error["msg"].removeprefix("Value error, ")
    if error["type"] == "missing":
        return f"{source}: key '{_key_name(loc)}' is missing; {_field_help(loc)}"
    if not loc:
        return f"{source}: {message}"
    return f"{source}: key '{_key_name(loc)}': {message}"


def _known_keys(loc: tuple) -> list[str]:
    model: type[BaseModel] = SweepSpec
    for part in loc:
        fields = {f.alias or name: f for name, f in model.model_fields.items()}
        model = fields[part].annotation
    return [f.alias or name for name, f in model.model_fields.items()]


def _field_help(loc: tuple) -> str:
    fields = {f.alias or name: f for name, f in SweepSpec.model_fields.items()}
    field = fields.get(loc[0]) if len(loc) == 1 else None
    return f"give {field.description}" if field is not None and field.description else "add it"
