"""Objects of a scene: their sources (files or bundled objects), placement, perturbations, and
the vertex regions that pins and handles hold."""

from __future__ import annotations

from collections.abc import Callable
from contextlib import contextmanager
from importlib import resources
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from frepd.errors import FrepdInputError
from frepd.geometry.generate import (
    MAX_PER_PATCH,
    grid_shell,
    object_from_mesh,
    paper_test_object,
    random_perturbations,
    solid_object,
)
from frepd.geometry.patches import PatchObject


def _data(name: str) -> Path:
    return Path(str(resources.files("frepd") / "data" / name))


def box_grid(cells: tuple[int, int, int], size: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """A box of nx×ny×nz cubes (each split into 6 tetrahedra around its main diagonal), centred
    at the origin, ``size`` (m) long per axis. Returns (vertices N×3, tets M×4)."""
    nx, ny, nz = cells
    axes = [np.linspace(-0.5, 0.5, n + 1) * s for n, s in zip(cells, size, strict=True)]
    V = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    index = np.arange(len(V)).reshape(nx + 1, ny + 1, nz + 1)
    tets = []
    for order in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        corner = np.zeros((nx, ny, nz, 3), dtype=np.int64)
        corner[...] = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1)
        path = [index[corner[..., 0], corner[..., 1], corner[..., 2]]]
        for axis in order:
            corner[..., axis] += 1
            path.append(index[corner[..., 0], corner[..., 1], corner[..., 2]])
        tets.append(np.stack(path, -1).reshape(-1, 4))
    return V, np.concatenate(tets)


def beam() -> PatchObject:
    """A 1 m × 0.2 m × 0.2 m solid beam along x (10×2×2 cubes)."""
    V, T = box_grid((10, 2, 2), (1.0, 0.2, 0.2))
    return solid_object(V, T, "beam")


def block() -> PatchObject:
    """A 0.2 m × 0.1 m × 0.2 m solid block (4×2×4 cubes)."""
    V, T = box_grid((4, 2, 4), (0.2, 0.1, 0.2))
    return solid_object(V, T, "block")


def bar() -> PatchObject:
    """A 0.6 m × 0.04 m × 0.04 m solid bar along x (24×2×2 cubes)."""
    V, T = box_grid((24, 2, 2), (0.6, 0.04, 0.04))
    return solid_object(V, T, "bar")


def organ() -> PatchObject:
    """A kidney-like solid, 0.16 m × 0.07 m × 0.10 m: a 8×4×6 box grid mapped smoothly onto an
    ellipsoid and bent about its short axis, so the surface is round and free of sharp edges."""
    V, T = box_grid((8, 4, 6), (2.0, 2.0, 2.0))
    x, y, z = V[:, 0], V[:, 1], V[:, 2]
    # the cube → ball map of Nowell (2005): smooth, one-to-one, keeps the grid's tets valid
    ball = np.stack([x * np.sqrt(1 - y**2 / 2 - z**2 / 2 + y**2 * z**2 / 3),
                     y * np.sqrt(1 - z**2 / 2 - x**2 / 2 + z**2 * x**2 / 3),
                     z * np.sqrt(1 - x**2 / 2 - y**2 / 2 + x**2 * y**2 / 3)], axis=1)
    P = ball * np.array([0.08, 0.035, 0.05])
    P[:, 2] -= 0.25 * (P[:, 0] / 0.08) ** 2 * 0.05  # the kidney bend
    return solid_object(P, T, "organ")


def sheet() -> PatchObject:
    """A 1 m × 1 m flat shell in the xz plane, 24×24 cells of two triangles."""
    obj = grid_shell((24, 24), 1.0 / 24)
    obj.name = "sheet"
    return obj


def spot(kind: str) -> PatchObject:
    """Keenan Crane's spot (CC0): the bundled tet mesh as a solid, or its surface as a shell."""
    return object_from_mesh(_data("spot_tets.vtk" if kind == "solid" else "spot.obj"), kind)


# name -> (maker(kind), kinds it comes in, whether it already carries its perturbations)
BUNDLED_OBJECTS: dict[str, tuple[Callable[[str], PatchObject], tuple[str, ...], bool]] = {
    "spot": (spot, ("solid", "shell"), False),
    "beam": (lambda kind: beam(), ("solid",), False),
    "block": (lambda kind: block(), ("solid",), False),
    "bar": (lambda kind: bar(), ("solid",), False),
    "organ": (lambda kind: organ(), ("solid",), False),
    "sheet": (lambda kind: sheet(), ("shell",), False),
    **{f"paper-test-{n}": ((lambda kind, n=n: paper_test_object(n)), ("shell",), True) for n in (1, 2, 3)},
}


def rotation_matrix(rotate_deg) -> np.ndarray:
    """Rotation about x, then y, then z (degrees, extrinsic axes)."""
    return Rotation.from_euler("xyz", rotate_deg, degrees=True).as_matrix()


def transformed(V: np.ndarray, transform) -> np.ndarray:
    """Vertices after a scene Transform: centre, size, scale, rotate, translate, bottom."""
    V = np.asarray(V, dtype=np.float64)
    lo, hi = V.min(axis=0), V.max(axis=0)
    if transform.center:
        V = V - 0.5 * (lo + hi)
    if transform.size is not None:
        V = V * (transform.size / (hi - lo).max())
    V = V * np.asarray(transform.scale, dtype=np.float64)
    V = V @ rotation_matrix(transform.rotate_deg).T + np.asarray(transform.translate)
    if transform.bottom is not None:
        V[:, 1] += transform.bottom - V[:, 1].min()
    return V


def _uniform_factor(old: np.ndarray, new: np.ndarray) -> float:
    """The uniform scale between two placements of a mesh, or NaN when it is not uniform."""
    a = np.linalg.norm(old - old.mean(axis=0), axis=1)
    b = np.linalg.norm(new - new.mean(axis=0), axis=1)
    factor = b.max() / a.max()
    return factor if np.allclose(b, factor * a, rtol=1e-9, atol=1e-12 * b.max()) else float("nan")


@contextmanager
def named_source(where: str, key: str):
    """Errors reading a file the scene names start with the scene file and its key."""
    try:
        yield
    except FrepdInputError as exc:
        raise FrepdInputError(f"{where}: {key}: {exc}") from None


def build_object(spec, base_dir: Path, where: str, key: str) -> PatchObject:
    """The world-space PatchObject of a scene ``[[objects]]`` entry (``key`` = its key path)."""
    source = spec.source
    carries = False
    if source in BUNDLED_OBJECTS:
        make, kinds, carries = BUNDLED_OBJECTS[source]
        kind = spec.kind or kinds[0]
        if kind not in kinds:
            raise FrepdInputError(f"{where}: {key}.kind: the bundled object '{source}' is a {' or '.join(kinds)}, "
                                  f"not a {kind}")
        obj = make(kind)
    else:
        path = Path(source) if Path(source).is_absolute() else base_dir / source
        with named_source(where, f"{key}.source"):
            if path.suffix.lower() == ".frep":
                from frepd.io.frep_format import load_frep

                obj, _, _ = load_frep(path)
                carries = True
            else:
                obj = object_from_mesh(path, spec.kind or "solid")
        if carries and spec.kind is not None and spec.kind != obj.kind:
            raise FrepdInputError(f"{where}: {key}.kind: '{source}' holds a {obj.kind}, not a {spec.kind}")
    obj.name = spec.name
    if carries and spec.perturbations is not None:
        raise FrepdInputError(f"{where}: {key}.perturbations: '{source}' already carries its perturbations; "
                              "remove this table (it is for plain meshes)")
    V = transformed(obj.vertices, spec.transform)
    if carries and obj.perturbation_count:
        factor = _uniform_factor(obj.vertices, V)
        if not np.isfinite(factor):
            raise FrepdInputError(f"{where}: {key}.transform: '{source}' carries perturbations, so it can only be "
                                  "scaled uniformly; give one scale factor")
        pert = dict(obj.perturbations)
        for name in ("height", "radii", "amplitude"):
            pert[name] = pert[name] * factor
        obj.perturbations = pert
    obj.vertices = V
    if spec.perturbations is not None:
        p = spec.perturbations
        if p.count is not None and p.count > MAX_PER_PATCH * obj.patch_count:
            raise FrepdInputError(f"{where}: {key}.perturbations.count: {p.count} is more than {MAX_PER_PATCH} per "
                                  f"patch; give at most {MAX_PER_PATCH * obj.patch_count} for its {obj.patch_count} "
                                  "patches")
        obj.perturbations = random_perturbations(obj, p.count, p.per_patch, p.amplitude, p.seed)
    obj.validate()
    return obj


def region_vertices(region, vertices: np.ndarray, where: str, what: str) -> np.ndarray:
    """Indices (into ``vertices``, the object's world positions) of a pin or handle region;
    an empty region is an error naming ``what`` (its key path and name)."""
    if region.indices is not None:
        idx = np.unique(np.asarray(region.indices, dtype=np.int64))
        if idx.size and idx.max() >= len(vertices):
            raise FrepdInputError(f"{where}: {what}.region.indices: vertex {int(idx.max())} does not exist "
                                  f"(the object has {len(vertices)} vertices)")
    elif region.box is not None:
        lo, hi = np.asarray(region.box[0]), np.asarray(region.box[1])
        lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
        idx = np.flatnonzero(np.all((vertices >= lo) & (vertices <= hi), axis=1))
    else:
        c, r = np.asarray(region.sphere.center), region.sphere.radius
        idx = np.flatnonzero(np.linalg.norm(vertices - c, axis=1) <= r)
    if idx.size == 0:
        lo, hi = vertices.min(axis=0).round(4).tolist(), vertices.max(axis=0).round(4).tolist()
        raise FrepdInputError(f"{where}: {what}.region holds no vertex of the object (which spans {lo} to {hi} m "
                              "after its transform); move or grow the region")
    return idx
