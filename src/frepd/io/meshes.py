"""Loading meshes: surfaces through trimesh (checked and merged by position), tetrahedral
meshes through meshio, and tetrahedralization of closed surfaces by TetGen (optional extra,
AGPL-3.0; boundary faces kept) or fTetWild (optional extra, MPL-2.0; remeshes the boundary),
each run in a child process inside a temporary folder."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

from frepd.errors import FrepdInputError
from frepd.io.checks import (
    check_closed,
    check_indices,
    check_no_self_intersection,
    check_surface,
    check_vertices,
)
from frepd.topology import tet_rest_frames

SURFACE_SUFFIXES = {".obj", ".ply", ".stl", ".off", ".glb", ".gltf"}
TET_SUFFIXES = {".msh", ".vtk", ".vtu", ".mesh", ".xdmf", ".med", ".inp"}
MESHERS = ("tetgen", "ftetwild")
MESHER_NAMES = {"tetgen": "TetGen", "ftetwild": "fTetWild"}
MESHER_MODULES = {"tetgen": "tetgen", "ftetwild": "wildmeshing"}
MESHER_EXTRAS = {"tetgen": "frepd[tetgen]", "ftetwild": "frepd[ftetwild]"}
MESHER_TIMEOUT_S = 600.0
# Modules that readers import lazily, and the package that provides each.
PACKAGES = {"charset_normalizer": "charset-normalizer", "meshio": "meshio", "trimesh": "trimesh",
            "pxr": "usd-core", "imageio_ffmpeg": "imageio-ffmpeg", "PIL": "pillow", "h5py": "h5py",
            "tetgen": "frepd[tetgen]", "wildmeshing": "frepd[ftetwild]"}


def missing_dependency(exc: ModuleNotFoundError, purpose: str) -> FrepdInputError:
    """The sentence for a module that is not installed: what needed it and what to install."""
    package = PACKAGES.get((exc.name or "").split(".")[0], exc.name)
    return FrepdInputError(f"{purpose} needs the Python package '{package}', which is not installed "
                           f"(no module '{exc.name}'); install it: pip install '{package}'")


def existing_file(path: str | Path, what: str = "mesh file") -> Path:
    """``path`` as a Path if it is a file; otherwise one sentence saying it is missing or a folder."""
    p = Path(path)
    if p.is_dir():
        raise FrepdInputError(f"{what} '{p}' is a folder, not a file; give the file inside it")
    if not p.is_file():
        raise FrepdInputError(f"{what} '{p}' does not exist; check the path")
    return p


def _obj_index_problem(path: Path) -> str | None:
    """Name the first face of an OBJ file that refers to a vertex the file does not have."""
    vertices = faces = 0
    with open(path, errors="replace") as lines:
        for number, line in enumerate(lines, start=1):
            fields = line.split()
            if not fields:
                continue
            if fields[0] == "v":
                vertices += 1
            elif fields[0] == "f":
                for field in fields[1:]:
                    try:
                        index = int(field.split("/")[0])
                    except ValueError:
                        return f"face {faces} (line {number}) has the index '{field}', which is not an integer"
                    if index == 0 or index > vertices or index < -vertices:
                        return (f"face {faces} (line {number}) refers to vertex {index}, but only {vertices} "
                                "vertices come before it")
                faces += 1
    return None


def _reader_said(exc: Exception) -> str:
    """What a mesh reader's exception says, in brackets and on one line (its text, never its
    class name), or nothing when it says nothing."""
    text = " ".join(str(exc).split())[:100]
    return f" ({text})" if text else ""


def _read_surface(p: Path):
    try:
        import trimesh

        return trimesh.load(p, force="mesh", process=False)
    except ModuleNotFoundError as exc:
        raise missing_dependency(exc, f"reading the surface '{p}'") from None
    except IndexError:
        problem = _obj_index_problem(p) if p.suffix.lower() == ".obj" else None
        if problem is None:
            raise FrepdInputError(f"'{p}' has a face that refers to a vertex that does not exist; "
                                  "fix the mesh's indices") from None
        raise FrepdInputError(f"'{p}' {problem}; fix the mesh's indices") from None
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise FrepdInputError(f"'{p}' could not be read as a surface mesh{_reader_said(exc)}; use OBJ, PLY, STL, "
                              "OFF or glTF") from None


def load_surface(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A triangle surface from a file: (V N×3 float64 m, F M×3 int64), vertices merged by
    position (so texture seams do not open a closed mesh), checked by
    :func:`frepd.io.checks.check_surface` (NaN, indices, degenerate, duplicate, non-manifold)."""
    import trimesh

    p = existing_file(path)
    if p.suffix.lower().lstrip(".") not in trimesh.available_formats():
        raise FrepdInputError(f"'{p}' is not a surface mesh file (its suffix is '{p.suffix}'); use OBJ, PLY, STL, "
                              "OFF or glTF")
    mesh = _read_surface(p)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise FrepdInputError(f"'{p}' holds no triangles; give a triangle surface mesh")
    return check_surface(np.asarray(mesh.vertices), np.asarray(mesh.faces), str(p))


def tetrahedralize(V: np.ndarray, F: np.ndarray, quality: bool = False, name: str = "surface",
                   mesher: str = "tetgen") -> tuple[np.ndarray, np.ndarray]:
    """Tetrahedralize a closed surface (V N×3 m, F M×3) in a child process.

    ``tetgen`` (default) keeps every boundary face (TetGen -pY, optionally q) and returns the
    surface vertices first, so F indexes the result; the surface must not intersect itself.
    ``ftetwild`` tolerates self-intersections but remeshes the boundary. Returns
    (vertices K×3 m, tets T×4)."""
    if mesher not in MESHERS:
        raise FrepdInputError(f"unknown mesher '{mesher}'; choose one of {', '.join(MESHERS)}")
    V, F = check_closed(*check_surface(V, F, name), name)
    if mesher == "tetgen":
        check_no_self_intersection(V, F, name)
    nodes, tets = run_mesher(mesher, V, F, quality, name)
    if len(tets) == 0:
        raise FrepdInputError(f"{MESHER_NAMES[mesher]} made no tetrahedra from '{name}'; check that the surface "
                              "encloses a volume")
    return nodes, tets


def run_mesher(mesher: str, V: np.ndarray, F: np.ndarray, quality: bool, name: str):
    """Tetrahedralize (V N×3 m, F M×3) with ``mesher`` in a child process (``frepd.io.mesher_process``)
    inside a temporary folder, without the checks of :func:`tetrahedralize`: a crash of the native
    library becomes a FrepdInputError, and the library's files stay in that folder. Returns
    (nodes K×3 m, tets T×4)."""
    import importlib.util

    label = MESHER_NAMES[mesher]
    if importlib.util.find_spec(MESHER_MODULES[mesher]) is None:
        raise FrepdInputError(f"tetrahedralizing '{name}' with {label} needs: pip install '{MESHER_EXTRAS[mesher]}'"
                              + (" (AGPL-3.0), or give a tet-mesh file" if mesher == "tetgen" else ""))
    source_root = str(Path(__file__).resolve().parents[2])  # the folder holding the frepd package
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [source_root, os.environ.get("PYTHONPATH")])))
    with tempfile.TemporaryDirectory(prefix="frepd-mesher-") as folder:
        source, target = Path(folder) / "surface.npz", Path(folder) / "tets.npz"
        np.savez(source, vertices=V, faces=F, quality=quality)
        try:
            done = subprocess.run([sys.executable, "-m", "frepd.io.mesher_process", mesher, str(source), str(target)],
                                  cwd=folder, env=env, capture_output=True, text=True, timeout=MESHER_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            raise FrepdInputError(f"{label} did not finish '{name}' within {MESHER_TIMEOUT_S:.0f} s; simplify the "
                                  "surface or give a tet-mesh file") from None
        try:  # a result written before a crash at exit still counts
            result = dict(np.load(target))
        except (OSError, ValueError, EOFError):
            raise FrepdInputError(f"{label} crashed on '{name}' ({_exit_cause(done)}); repair the surface (it may "
                                  "intersect itself or have near-degenerate faces), or use the other mesher "
                                  f"(--mesher {'ftetwild' if mesher == 'tetgen' else 'tetgen'})") from None
        if "error" in result:
            raise FrepdInputError(f"{label} could not tetrahedralize '{name}' ({result['error']}); repair the surface"
                                  + (", or use the fTetWild mesher (--mesher ftetwild), which remeshes it"
                                     if mesher == "tetgen" else ""))
        return result["nodes"], result["tets"]


def _exit_cause(done: subprocess.CompletedProcess) -> str:
    """'signal SIGABRT: free(): invalid next size' or 'exit code 1: ...' of a finished child."""
    if done.returncode < 0:
        cause = f"signal {signal.Signals(-done.returncode).name}"
    else:
        cause = f"exit code {done.returncode}"
    lines = [line.strip() for line in (done.stderr or "").splitlines() if line.strip()]
    return f"{cause}: {lines[-1][:120]}" if lines else cause


def load_tet_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Tetrahedral mesh (N×3 m, M×4) from any meshio format; unused vertices are removed,
    inverted elements are re-wound (with a warning when only some are), degenerate ones are
    refused by index."""
    p = existing_file(path)
    try:
        import meshio

        mesh = meshio.read(p)
    except ModuleNotFoundError as exc:
        raise missing_dependency(exc, f"reading the tet mesh '{p}'") from None
    except Exception as exc:  # meshio raises ReadError, ValueError, KeyError ...
        raise FrepdInputError(f"'{p}' could not be read as a tetrahedral mesh{_reader_said(exc)}") from None
    blocks = [c.data for c in mesh.cells if c.type == "tetra"]
    if not blocks or sum(len(b) for b in blocks) == 0:
        raise FrepdInputError(f"'{p}' contains no tetrahedra; give a tet mesh or a closed surface")
    V = check_vertices(np.asarray(mesh.points, dtype=np.float64)[:, :3], str(p))
    tets = check_indices(np.concatenate(blocks), len(V), str(p), "tetrahedron", 4)
    used = np.unique(tets)
    remap = np.full(len(V), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    V, tets = V[used], remap[tets]
    tets, _, _, flipped = tet_rest_frames(V, tets, f"'{p}' tetrahedron")
    if 0 < flipped < len(tets):
        warnings.warn(f"'{p}': {flipped} of {len(tets)} tetrahedra were inverted and have been re-wound",
                      UserWarning, stacklevel=2)
    return V, tets


def load_solid(path: str | Path, quality: bool = False, mesher: str = "tetgen") -> tuple[np.ndarray, np.ndarray]:
    """A solid (N×3 m, M×4) from a tet-mesh file, or from a closed surface tetrahedralized by ``mesher``."""
    p = existing_file(path)
    suffix = p.suffix.lower()
    if suffix in TET_SUFFIXES:
        return load_tet_mesh(p)
    if suffix in SURFACE_SUFFIXES:
        V, F = load_surface(p)
        return tetrahedralize(V, F, quality=quality, name=str(p), mesher=mesher)
    raise FrepdInputError(f"'{p}' has unknown mesh type '{suffix}'; use a surface "
                          f"({', '.join(sorted(SURFACE_SUFFIXES))}) or a tet mesh ({', '.join(sorted(TET_SUFFIXES))})")
