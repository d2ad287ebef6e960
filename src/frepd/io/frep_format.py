"""The ``.frep`` file: a JSON, versioned description of a free-form patch object (docs/frep-format.md).

Validated on load with pydantic; every problem becomes one FrepdInputError sentence naming
the file and the field, patch or perturbation."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from frepd.errors import FrepdInputError, not_utf8
from frepd.geometry.generate import object_from_mesh, solid_object
from frepd.geometry.patches import PERTURBATION_FIELDS, PatchObject
from frepd.io.atomic import write_text_atomic
from frepd.io.checks import check_indices, check_surface, check_vertices
from frepd.io.meshes import existing_file
from frepd.physics.materials import Material

FORMAT_VERSION = 1
_STRICT = ConfigDict(extra="forbid", allow_inf_nan=False)
Index = Annotated[int, Field(ge=0, lt=2**31)]  # a vertex or patch index: the kernels use int32


class BaseMeshSpec(BaseModel):
    """Either ``path`` (relative to the .frep file) or inline arrays."""

    model_config = _STRICT
    path: str | None = None
    vertices: list[tuple[float, float, float]] | None = None
    triangles: list[tuple[Index, Index, Index]] | None = None
    tetrahedra: list[tuple[Index, Index, Index, Index]] | None = None

    @model_validator(mode="after")
    def _one_source(self):
        if (self.path is None) == (self.vertices is None):
            raise ValueError("give either 'path' or inline 'vertices'")
        if self.vertices is not None and self.triangles is None and self.tetrahedra is None:
            raise ValueError("inline vertices need 'triangles' (or 'tetrahedra' for a solid)")
        return self


class PerturbationSpec(BaseModel):
    """Columns of equal length; units m and rad."""

    model_config = _STRICT
    patch: list[Index] = []
    barycentric: list[tuple[float, float, float]] = []
    height: list[float] = []
    radii: list[tuple[float, float, float]] = []
    angle: list[float] = []
    amplitude: list[float] = []

    @model_validator(mode="after")
    def _equal_lengths(self):
        lengths = {name: len(getattr(self, name)) for name in PERTURBATION_FIELDS}
        if len(set(lengths.values())) > 1:
            raise ValueError(f"columns differ in length: {lengths}")
        return self


class FrepSpec(BaseModel):
    """A whole .frep file: format tag, version, kind, base mesh, perturbations and an optional material."""

    model_config = _STRICT
    format: Literal["frep"]
    version: int
    kind: Literal["solid", "shell"]
    base_mesh: BaseMeshSpec
    perturbations: PerturbationSpec = PerturbationSpec()
    material: dict | None = None

    @field_validator("version")
    @classmethod
    def _known_version(cls, v: int) -> int:
        if v != FORMAT_VERSION:
            raise ValueError(f"unknown format version {v}; this frepd reads version {FORMAT_VERSION}")
        return v


def _describe(exc: ValidationError, path: Path) -> str:
    """One sentence for the first problem pydantic found in the .frep file at ``path``."""
    err = exc.errors()[0]
    loc = ".".join(str(x) for x in err["loc"]) or "file"
    if err["type"] == "missing":
        return f"{path} is missing the field '{loc}'"
    if err["type"] == "extra_forbidden":
        return f"{path}: field '{loc}' is not a .frep field"
    message = err["msg"].removeprefix("Value error, ")[:160]
    return f"{path}: field '{loc}': {message[:1].lower()}{message[1:]}"


def _not_json(exc: ValueError | RecursionError, text: str | None) -> str:
    """Why the text of a .frep file is not a JSON document, in words (the file's name goes
    before): not UTF-8, nested too deeply, ending early, or where the JSON syntax breaks."""
    if isinstance(exc, UnicodeDecodeError):
        return f"{not_utf8(exc)}; a .frep file is JSON"
    if isinstance(exc, RecursionError):
        return "nests its lists or objects too deeply to be a .frep file"
    where = f"line {exc.lineno}, column {exc.colno}"
    if text is not None and exc.pos >= len(text.rstrip()):
        return f"ends early at {where}: its JSON document is incomplete"
    return f"is not valid JSON at {where} ({exc.msg[:1].lower()}{exc.msg[1:]})"


def load_frep(path: str | Path) -> tuple[PatchObject, dict | None, FrepSpec]:
    """Read and validate a .frep file. Returns (object, material dict or None, the parsed spec)."""
    path = existing_file(path, "object file")
    text = None
    try:
        text = path.read_text(encoding="utf-8")
        raw = json.loads(text)
    except OSError as exc:
        raise FrepdInputError(f"object file '{path}' cannot be read ({exc.strerror}); check its permissions") from None
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise FrepdInputError(f"'{path}' {_not_json(exc, text)}") from None
    if not isinstance(raw, dict):
        raise FrepdInputError(f"'{path}' must hold a JSON object with 'format': 'frep'")
    try:
        spec = FrepSpec.model_validate(raw)
    except ValidationError as exc:
        raise FrepdInputError(_describe(exc, path)) from None
    mesh = spec.base_mesh
    if mesh.path is not None:
        mesh_path = path.parent / mesh.path
        if not mesh_path.is_file():
            state = "is a folder" if mesh_path.is_dir() else "does not exist"
            raise FrepdInputError(f"{path}: base mesh '{mesh.path}' (resolved to '{mesh_path}') {state}; "
                                  "give the path of a mesh file relative to the .frep file")
        obj = object_from_mesh(mesh_path, spec.kind)
    else:
        name = f"{path} base_mesh"
        V = check_vertices(np.asarray(mesh.vertices, dtype=np.float64).reshape(-1, 3), name)
        if spec.kind == "solid" and mesh.tetrahedra is not None:
            T = check_indices(np.asarray(mesh.tetrahedra, dtype=np.int64).reshape(-1, 4), len(V), name,
                              "tetrahedron", 4)
            F = None if mesh.triangles is None else check_surface(V, _rows(mesh.triangles), name, merge=False)[1]
            obj = solid_object(V, T, f"{path} base_mesh", triangles=F)
        elif spec.kind == "solid":
            raise FrepdInputError(f"{path}: an inline solid needs 'tetrahedra'")
        else:
            V, F = check_surface(V, _rows(mesh.triangles), name, merge=False)
            obj = PatchObject("shell", V, F, name=path.name)
    obj.name = path.name
    pert = spec.perturbations
    obj.perturbations = {
        "patch": np.asarray(pert.patch, dtype=np.int64),
        "barycentric": np.asarray(pert.barycentric, dtype=np.float64).reshape(-1, 3),
        "height": np.asarray(pert.height, dtype=np.float64),
        "radii": np.asarray(pert.radii, dtype=np.float64).reshape(-1, 3),
        "angle": np.asarray(pert.angle, dtype=np.float64),
        "amplitude": np.asarray(pert.amplitude, dtype=np.float64),
    }
    obj.validate()
    if spec.material is not None:
        _check_material(path, spec.material)
    return obj, spec.material, spec


def _check_material(path: Path, material: dict) -> None:
    """Refuse a ``material`` that frepd.Material would not accept, naming the field."""
    fields = {f.name for f in dataclasses.fields(Material)}
    unknown = sorted(set(material) - fields)
    if unknown:
        raise FrepdInputError(f"{path}: field 'material.{unknown[0]}' is not a material field; use "
                              f"{', '.join(sorted(fields))}")
    try:
        Material(**{k: tuple(v) if isinstance(v, list) else v for k, v in material.items()})
    except FrepdInputError as exc:
        raise FrepdInputError(f"{path}: {exc}") from None


def _rows(triangles) -> np.ndarray:
    return np.asarray(triangles, dtype=np.int64).reshape(-1, 3)


def frep_document(obj: PatchObject, mesh_path: str | None = None, material: dict | None = None) -> dict:
    """The JSON document of ``obj``: its base mesh by ``mesh_path`` (as written) or inline."""
    if mesh_path is not None:
        base = {"path": mesh_path}
    else:
        base = {"vertices": obj.vertices.tolist(), "triangles": obj.triangles.tolist()}
        if obj.kind == "solid":
            base["tetrahedra"] = obj.tets.tolist()
    pert = obj.perturbations
    doc = {"format": "frep", "version": FORMAT_VERSION, "kind": obj.kind, "base_mesh": base,
           "perturbations": {k: np.asarray(pert[k]).tolist() for k in PERTURBATION_FIELDS}}
    if material is not None:
        doc["material"] = material
    return doc


def save_frep(obj: PatchObject, path: str | Path, mesh_file: str | Path | None = None,
              material: dict | None = None) -> None:
    """Write ``obj`` to ``path``; ``mesh_file`` (a real path) is stored relative to the .frep."""
    obj.validate()
    path = Path(path)
    rel = None if mesh_file is None else os.path.relpath(Path(mesh_file).resolve(), path.resolve().parent)
    write_text_atomic(path, json.dumps(frep_document(obj, rel, material)))
