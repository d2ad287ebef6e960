"""Writing tessellated surfaces: OBJ / PLY / glTF per frame (trimesh) and time-sampled USD
animations (usd-core)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from frepd.errors import FrepdInputError

MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf")
USD_SUFFIXES = (".usd", ".usda", ".usdc")


def write_mesh(path: str | Path, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None) -> None:
    """One surface to OBJ, PLY, GLB or glTF (chosen by suffix); vertices in m."""
    import trimesh

    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise FrepdInputError(f"cannot write '{path.suffix}' meshes; use {', '.join(MESH_SUFFIXES + USD_SUFFIXES)}")
    mesh = trimesh.Trimesh(vertices, faces, vertex_normals=normals, process=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(path)


def write_usd_animation(path: str | Path, frames: list[np.ndarray], faces: np.ndarray,
                        normals: list[np.ndarray] | None = None, fps: float = 30.0) -> None:
    """A UsdGeom.Mesh whose points (and normals) are time-sampled, one sample per frame."""
    from pxr import Gf, Usd, UsdGeom, Vt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(max(len(frames) - 1, 0))
    stage.SetTimeCodesPerSecond(fps)
    root = UsdGeom.Xform.Define(stage, "/frepd")
    stage.SetDefaultPrim(root.GetPrim())
    mesh = UsdGeom.Mesh.Define(stage, "/frepd/surface")
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(faces)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(np.asarray(faces, dtype=np.int32).reshape(-1).tolist()))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    points = mesh.CreatePointsAttr()
    normal_attr = mesh.CreateNormalsAttr() if normals is not None else None
    if normal_attr is not None:
        mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    extent = mesh.CreateExtentAttr()
    for k, verts in enumerate(frames):
        v = np.asarray(verts, dtype=np.float32)
        points.Set(Vt.Vec3fArray.FromNumpy(v), k)
        extent.Set(Vt.Vec3fArray([Gf.Vec3f(*v.min(axis=0).tolist()), Gf.Vec3f(*v.max(axis=0).tolist())]), k)
        if normal_attr is not None:
            normal_attr.Set(Vt.Vec3fArray.FromNumpy(np.asarray(normals[k], dtype=np.float32)), k)
    stage.GetRootLayer().Save()


def load_states(path: str | Path, vertex_count: int) -> np.ndarray:
    """Positions from a state file: an .npz with ``q`` (N×3) or ``frames`` (F×N×3), in m.
    Returns F×N×3."""
    path = Path(path)
    if not path.is_file():
        raise FrepdInputError(f"state file '{path}' does not exist")
    try:
        data = np.load(path)
        q = data["frames"] if "frames" in data else data["q"]
    except Exception as exc:  # numpy raises many types for bad files
        raise FrepdInputError(f"'{path}' is not a state file (.npz with 'q' or 'frames'): "
                              f"{type(exc).__name__}") from None
    q = np.asarray(q, dtype=np.float64)
    if q.ndim == 2:
        q = q[None]
    if q.ndim != 3 or q.shape[1:] != (vertex_count, 3):
        raise FrepdInputError(f"'{path}' holds positions of shape {q.shape[1:]}, the object has ({vertex_count}, 3)")
    if not np.all(np.isfinite(q)):
        raise FrepdInputError(f"'{path}' holds NaN or inf positions")
    return q
