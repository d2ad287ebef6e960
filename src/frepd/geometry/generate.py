"""Making patch objects: from meshes, with seeded random perturbations whose supports fit their
prisms, and the paper's three test objects (regular triangle grids)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from frepd.errors import FrepdInputError
from frepd.geometry.patches import PatchObject
from frepd.io.checks import check_closed
from frepd.io.meshes import MESHERS, SURFACE_SUFFIXES, existing_file, load_solid, load_surface, tetrahedralize
from frepd.topology import boundary_faces, face_apex, tet_rest_frames

# The paper's test objects (Vyatkin & Dolgovesov 2023, §tests): patches, perturbations, grid.
PAPER_TESTS = {1: (1200, 3832, (30, 20)), 2: (1000, 3484, (25, 20)), 3: (200, 664, (10, 10))}
SUPPORT_SAFETY = 0.9  # supports use at most 90 % of the distance to each side plane
MAX_PER_PATCH = 64  # more perturbations than this on one patch is a typo, and costs memory for nothing
MAX_AMPLITUDE = 10.0  # relative amplitudes beyond this are spikes ten times taller than wide


def solid_object(vertices: np.ndarray, tets: np.ndarray, name: str = "solid",
                 triangles: np.ndarray | None = None) -> PatchObject:
    """A solid on a tet mesh (winding made positive). Its patches are ``triangles`` (outward
    faces, each of exactly one tetrahedron) or, by default, the mesh's outward boundary faces."""
    tets, _, _, _ = tet_rest_frames(vertices, tets, f"{name} tetrahedron")
    if triangles is None:
        triangles = boundary_faces(tets)
    return PatchObject("solid", vertices, triangles, tets=tets, apex=face_apex(triangles, tets, name), name=name)


def object_from_mesh(path: str | Path, kind: str, quality: bool = False, mesher: str = "tetgen") -> PatchObject:
    """A perturbation-free object on the mesh at ``path``: a shell on a surface, or a solid on a
    tet mesh or on a closed surface, tetrahedralized by ``mesher`` ("tetgen" keeps every face
    as a patch; "ftetwild" remeshes the surface and its boundary faces become the patches)."""
    path = existing_file(path)
    if kind not in ("solid", "shell"):
        raise FrepdInputError(f"object kind must be 'solid' or 'shell', got {kind!r}")
    if mesher not in MESHERS:
        raise FrepdInputError(f"unknown mesher '{mesher}'; choose one of {', '.join(MESHERS)}")
    if kind == "shell":
        V, F = load_surface(path)
        return PatchObject("shell", V, F, name=path.name)
    if path.suffix.lower() in SURFACE_SUFFIXES:
        V, F = check_closed(*load_surface(path), str(path))
        nodes, tets = tetrahedralize(V, F, quality=quality, name=str(path), mesher=mesher)
        return solid_object(nodes, tets, path.name, triangles=F if mesher == "tetgen" else None)
    V, T = load_solid(path)
    return solid_object(V, T, path.name)


def random_perturbations(obj: PatchObject, count: int | None = None, per_patch: int | None = None,
                         amplitude: float = 0.3, seed: int = 0) -> dict[str, np.ndarray]:
    """Seeded perturbations: ``count`` spread as evenly as possible over the patches, or
    ``per_patch`` on each. Radii are 30-70 % of the patch's inradius (shrunk until the support
    fits the prism), amplitudes ``amplitude`` × the in-plane radius, 3 in 4 of them bumps."""
    P = obj.patch_count
    if (count is None) == (per_patch is None):
        raise FrepdInputError("give exactly one of --perturbations N or --per-patch K, not both")
    if count is not None and not 0 <= count <= MAX_PER_PATCH * P:
        raise FrepdInputError(f"--perturbations {count}: give a count from 0 to {MAX_PER_PATCH} per patch "
                              f"({MAX_PER_PATCH * P} on these {P} patches)")
    if per_patch is not None and not 0 <= per_patch <= MAX_PER_PATCH:
        raise FrepdInputError(f"--per-patch {per_patch}: give a count from 0 to {MAX_PER_PATCH}")
    if not np.isfinite(amplitude) or not 0 <= amplitude <= MAX_AMPLITUDE:
        raise FrepdInputError(f"--amplitude {amplitude!r}: give a number from 0 to {MAX_AMPLITUDE:g} "
                              "(times each perturbation's in-plane radius)")
    if not 0 <= seed < 2**63:
        raise FrepdInputError(f"--seed {seed}: give an integer from 0 to 2^63 - 1")
    rng = np.random.default_rng(seed)
    if per_patch is not None:
        patch = np.repeat(np.arange(P), per_patch)
    else:
        extra = rng.choice(P, size=count % P, replace=False) if count % P else np.zeros(0, np.int64)
        patch = np.sort(np.concatenate([np.repeat(np.arange(P), count // P), extra]))
    k = len(patch)
    bary = rng.dirichlet((4.0, 4.0, 4.0), size=k)
    inradius = obj.inradius()[patch]
    radii = np.empty((k, 3))
    radii[:, :2] = inradius[:, None] * rng.uniform(0.3, 0.7, size=(k, 2))
    angle = rng.uniform(0.0, np.pi, size=k)
    trial = PatchObject(obj.kind, obj.vertices, obj.triangles,
                        {"patch": patch, "barycentric": bary, "height": np.zeros(k), "radii": radii,
                         "angle": angle, "amplitude": np.zeros(k)}, obj.tets, obj.apex, obj.name)
    radii[:, 2] = 1.0
    radii[:, :2] *= np.minimum(1.0, SUPPORT_SAFETY * _fit_ratio(trial))[:, None]
    mean_r = radii[:, :2].mean(axis=1)
    radii[:, 2] = mean_r * rng.uniform(0.5, 1.0, size=k)
    height = rng.uniform(-0.3, 0.3, size=k) * radii[:, 2]
    sign = np.where(rng.uniform(size=k) < 0.75, 1.0, -1.0)
    return {"patch": patch.astype(np.int64), "barycentric": bary, "height": height, "radii": radii,
            "angle": angle, "amplitude": amplitude * mean_r * sign}


def _fit_ratio(obj: PatchObject) -> np.ndarray:
    """min over the three side planes of distance / support: above 1 the support fits."""
    distance, support = obj.side_clearance()
    return (distance / support).min(axis=1)


def grid_shell(cells: tuple[int, int], cell_size: float = 1.0 / 30.0) -> PatchObject:
    """A flat regular triangle grid (nx × ny cells, two triangles each) in the xz plane, normal +y."""
    nx, ny = cells
    xs, zs = np.arange(nx + 1) * cell_size, np.arange(ny + 1) * cell_size
    V = np.array([[x, 0.0, z] for z in zs for x in xs])
    V -= V.mean(axis=0)
    idx = lambda i, j: j * (nx + 1) + i  # noqa: E731
    F = []
    for j in range(ny):
        for i in range(nx):
            a, b, c, d = idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)
            F += [(a, c, b), (a, d, c)]
    return PatchObject("shell", V, np.asarray(F, dtype=np.int64), name=f"grid{nx}x{ny}")


def paper_test_object(test: int, seed: int = 2023) -> PatchObject:
    """The paper's test ``test`` (1, 2 or 3): its patch and perturbation counts exactly."""
    if test not in PAPER_TESTS:
        raise FrepdInputError(f"the paper has tests 1, 2 and 3, not {test!r}")
    patches, perturbations, cells = PAPER_TESTS[test]
    obj = grid_shell(cells)
    assert obj.patch_count == patches
    obj.perturbations = random_perturbations(obj, count=perturbations, amplitude=0.4, seed=seed + test)
    obj.name = f"paper_test{test}"
    return obj
