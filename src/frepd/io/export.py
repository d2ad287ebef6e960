"""Writing tessellated surfaces: OBJ / PLY / glTF per frame (trimesh) and time-sampled USD
animations (usd-core)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from frepd.errors import FrepdInputError
from frepd.io.atomic import atomic_path
from frepd.io.meshes import existing_file

MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf")
USD_SUFFIXES = (".usd", ".usda", ".usdc")


def _finite_frame(vertices: np.ndarray, path: Path, frame: int) -> np.ndarray:
    v = np.asarray(vertices)
    if not np.isfinite(v).all():
        raise FrepdInputError(f"frame {frame} for '{path}' has NaN or inf positions; export a frame that "
                              "simulated correctly (--frame)")
    return v


def write_mesh(path: str | Path, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None) -> None:
    """One surface to OBJ, PLY, GLB or glTF (chosen by suffix), atomically; vertices in m."""
    import trimesh

    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise FrepdInputError(f"cannot write '{path.suffix}' meshes; use {', '.join(MESH_SUFFIXES + USD_SUFFIXES)}")
    mesh = trimesh.Trimesh(_finite_frame(vertices, path, 0), faces, vertex_normals=normals, process=False)
    with atomic_path(path) as tmp:
        mesh.export(tmp, file_type=path.suffix.lower().lstrip("."))


def write_usd_animation(path: str | Path, frames: list[np.ndarray], faces: np.ndarray,
                        normals: list[np.ndarray] | None = None, fps: float = 30.0) -> None:
    """A UsdGeom.Mesh whose points (and normals) are time-sampled, one sample per frame, written atomically."""
    try:
        from pxr import Gf, Usd, UsdGeom, Vt
    except ModuleNotFoundError:
        raise FrepdInputError("writing USD needs the Python package 'usd-core'; install it: "
                              "pip install usd-core") from None

    path = Path(path)
    frames = [_finite_frame(v, path, k) for k, v in enumerate(frames)]
    with atomic_path(path) as tmp:
        stage = Usd.Stage.CreateNew(str(tmp))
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
        del stage  # release the layer before the file is renamed


def load_states(path: str | Path, vertex_count: int | None) -> np.ndarray:
    """Positions from a state file: an .npz with ``q`` (N×3) or ``frames`` (F×N×3), in m, N =
    ``vertex_count`` (None: any). Returns F×N×3."""
    path = existing_file(path, "state file")
    try:
        with np.load(path) as data:
            q = np.asarray(data["frames"] if "frames" in data else data["q"], dtype=np.float64)
    except KeyError:
        raise FrepdInputError(f"'{path}' holds neither 'q' nor 'frames'; a state file is an .npz with one of "
                              "them") from None
    except Exception:  # numpy raises many types for bad files
        raise FrepdInputError(f"'{path}' is not a state file (an .npz with 'q' or 'frames')") from None
    if q.ndim == 2:
        q = q[None]
    expected = f"({vertex_count}, 3)" if vertex_count is not None else "(N, 3)"
    if q.ndim != 3 or q.shape[2] != 3 or (vertex_count is not None and q.shape[1] != vertex_count):
        raise FrepdInputError(f"'{path}' holds positions of shape {q.shape[1:]}, where {expected} is needed")
    bad = np.flatnonzero(~np.isfinite(q).all(axis=(1, 2)))
    if bad.size:
        raise FrepdInputError(f"'{path}' frame {int(bad[0])} holds NaN or inf positions; simulate it again")
    return q
