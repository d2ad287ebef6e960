"""Loading meshes: surfaces through trimesh (vertices merged by position), tetrahedral meshes
through meshio, and tetrahedralization of closed surfaces through TetGen (optional extra,
AGPL-3.0) with boundary faces preserved."""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

import numpy as np

from frepd.errors import FrepdInputError

SURFACE_SUFFIXES = {".obj", ".ply", ".stl", ".off", ".glb", ".gltf"}
TET_SUFFIXES = {".msh", ".vtk", ".vtu", ".mesh", ".xdmf", ".med", ".inp"}


def _existing(path: str | Path) -> Path:
    p = Path(path)
    if not p.is_file():
        raise FrepdInputError(f"mesh file '{p}' does not exist; check the path")
    return p


def load_surface(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Triangle surface (V×3 float64, F×3 int64) with vertices merged by position, so texture
    seams do not open a closed mesh."""
    import trimesh

    p = _existing(path)
    try:
        mesh = trimesh.load(p, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise FrepdInputError(f"'{p}' could not be read as a surface mesh ({type(exc).__name__}); "
                              "use OBJ, PLY or STL") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise FrepdInputError(f"'{p}' holds no triangles; give a triangle surface mesh")
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    mesh.remove_unreferenced_vertices()
    V = np.asarray(mesh.vertices, dtype=np.float64)
    if not np.all(np.isfinite(V)):
        raise FrepdInputError(f"'{p}' has vertices that are NaN or inf; fix the file")
    return V, np.asarray(mesh.faces, dtype=np.int64)


def check_closed(V: np.ndarray, F: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Refuse open or non-manifold surfaces; return them wound outwards."""
    import trimesh

    mesh = trimesh.Trimesh(V, F, process=False)
    if not mesh.is_watertight:
        raise FrepdInputError(f"surface '{name}' is open or non-manifold, so it bounds no solid; "
                              "close it or simulate it as a shell")
    if not mesh.is_winding_consistent:
        raise FrepdInputError(f"surface '{name}' has inconsistent face winding; repair its orientation")
    if mesh.volume < 0:
        F = F[:, ::-1].copy()
    return V, F


MESHERS = ("tetgen", "ftetwild")


def tetrahedralize(V: np.ndarray, F: np.ndarray, quality: bool = False, name: str = "surface",
                   mesher: str = "tetgen"):
    """Tetrahedralize a closed surface.

    ``tetgen`` (default) keeps every boundary face (TetGen -pY, optionally q) and returns the
    surface vertices first; ``ftetwild`` (fTetWild, MPL-2.0) tolerates self-intersections but
    remeshes the boundary. Returns (vertices N×3, tets M×4)."""
    if mesher not in MESHERS:
        raise FrepdInputError(f"unknown mesher '{mesher}'; choose one of {', '.join(MESHERS)}")
    if mesher == "ftetwild":
        return _ftetwild(V, F, name)
    try:
        import tetgen
    except ImportError as exc:
        raise FrepdInputError("tetrahedralizing a surface needs TetGen: pip install 'frepd[tetgen]' "
                              "(AGPL-3.0), or give a tet-mesh file") from exc
    V, F = check_closed(V, F, name)
    try:
        nodes, elems, *_ = tetgen.TetGen(V, F.astype(np.int32)).tetrahedralize(
            plc=True, nobisect=True, quality=quality, quiet=True)
    except RuntimeError as exc:
        raise FrepdInputError(f"TetGen could not tetrahedralize '{name}' ({str(exc).strip()}); repair the "
                              "surface, or use the fTetWild mesher (--mesher ftetwild), which remeshes it") from exc
    return np.asarray(nodes, dtype=np.float64), np.asarray(elems, dtype=np.int64)


@contextlib.contextmanager
def _quiet_native_output():
    """Silence a native library's progress prints on stdout (file descriptor 1)."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(saved, 1)
            os.close(saved)


def _ftetwild(V: np.ndarray, F: np.ndarray, name: str):
    try:
        import wildmeshing
    except ImportError as exc:
        raise FrepdInputError("the fTetWild mesher needs: pip install 'frepd[ftetwild]'") from exc
    check_closed(V, F, name)
    mesher = wildmeshing.Tetrahedralizer(stop_quality=10, epsilon=1e-3, edge_length_r=0.05)
    with _quiet_native_output():
        mesher.set_mesh(V, F.astype(np.int32))
        mesher.tetrahedralize()
        nodes, elems, *_ = mesher.get_tet_mesh()
    return np.asarray(nodes, dtype=np.float64), np.asarray(elems, dtype=np.int64)


def load_tet_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Tetrahedral mesh (N×3, M×4) from any meshio format; unused vertices are removed."""
    import meshio

    p = _existing(path)
    try:
        mesh = meshio.read(p)
    except Exception as exc:  # meshio raises ReadError, ValueError, KeyError ...
        raise FrepdInputError(f"'{p}' could not be read as a tetrahedral mesh ({type(exc).__name__})") from exc
    blocks = [c.data for c in mesh.cells if c.type == "tetra"]
    if not blocks:
        raise FrepdInputError(f"'{p}' contains no tetrahedra; give a tet mesh or a closed surface")
    tets = np.concatenate(blocks).astype(np.int64)
    V = np.asarray(mesh.points, dtype=np.float64)[:, :3]
    if tets.min() < 0 or tets.max() >= len(V):
        raise FrepdInputError(f"'{p}' has a tetrahedron that refers to a missing vertex")
    used = np.unique(tets)
    remap = np.full(len(V), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return V[used], remap[tets]


def load_solid(path: str | Path, quality: bool = False, mesher: str = "tetgen") -> tuple[np.ndarray, np.ndarray]:
    """A solid from a tet-mesh file, or from a closed surface that is tetrahedralized."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in TET_SUFFIXES:
        return load_tet_mesh(p)
    if suffix in SURFACE_SUFFIXES:
        V, F = load_surface(p)
        return tetrahedralize(V, F, quality=quality, name=str(p), mesher=mesher)
    raise FrepdInputError(f"'{p}' has unknown mesh type '{suffix}'; use a surface "
                          f"({', '.join(sorted(SURFACE_SUFFIXES))}) or a tet mesh ({', '.join(sorted(TET_SUFFIXES))})")
