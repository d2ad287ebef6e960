"""Free-form patch objects on the host: base mesh, perturbations in each patch's local frame,
validation of the support rule, and the arrays the patch kernels read.

A perturbation lives in its patch's frame: origin X1, e1 along X1→X2, n the outward unit
normal, e2 = n × e1. Its centre is ``Σ b_k X_k + height·n`` (barycentric b, height in m), its
ellipsoid has radii (r1, r2) in the plane, rotated by ``angle`` (rad) from e1, and r3 along n;
``amplitude`` (m) is signed: positive makes a bump, negative a dent (docs/design.md, "Free-form patches")."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from frepd.errors import FrepdInputError

PERTURBATION_FIELDS = ("patch", "barycentric", "height", "radii", "angle", "amplitude")
# Supports must clear the prism's side planes by this fraction of the patch's inradius.
SUPPORT_CLEARANCE = 1e-9
# grid cells of surface_reach's search of each patch's height range
REACH_CELLS = 512
# at most this many patches and perturbations per pass of that search: a few arrays of
# REACH_CHUNK × REACH_CELLS float64 (17 MB each)
REACH_CHUNK = 4096
# Heights, radii and amplitudes larger than this many times the object's size are refused: they
# are unit mix-ups, and float32 kernels lose the object's detail under them.
MAX_RELATIVE_SIZE = 10.0


def empty_perturbations() -> dict[str, np.ndarray]:
    """Perturbation columns with no rows, one per name of PERTURBATION_FIELDS."""
    return {"patch": np.zeros(0, np.int64), "barycentric": np.zeros((0, 3)), "height": np.zeros(0),
            "radii": np.zeros((0, 3)), "angle": np.zeros(0), "amplitude": np.zeros(0)}


@dataclass
class PatchObject:
    """A functionally defined object: ``kind`` "solid" or "shell"; ``vertices`` (N×3, m) and
    outward-wound ``triangles`` (P×3, the patches); for solids ``tets`` (M×4, the surface
    vertices first) and ``apex`` (P,), each patch's boundary tetrahedron's fourth vertex."""

    kind: str
    vertices: np.ndarray
    triangles: np.ndarray
    perturbations: dict[str, np.ndarray] = field(default_factory=empty_perturbations)
    tets: np.ndarray | None = None
    apex: np.ndarray | None = None
    name: str = "object"

    @property
    def patch_count(self) -> int:
        """Number of patches P (base triangles)."""
        return len(self.triangles)

    @property
    def perturbation_count(self) -> int:
        """Number of perturbations K."""
        return len(self.perturbations["patch"])

    # -- frames ---------------------------------------------------------------------------
    def frames(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per patch e1, e2, n (P×3 each), from the rest base triangles."""
        X = self.vertices[self.triangles]
        e1 = X[:, 1] - X[:, 0]
        n = np.cross(e1, X[:, 2] - X[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        return e1, np.cross(n, e1), n

    def inradius(self) -> np.ndarray:
        """Inradius of every base triangle (P,), m."""
        X = self.vertices[self.triangles]
        a, b, c = (np.linalg.norm(X[:, (k + 1) % 3] - X[:, k], axis=1) for k in range(3))
        area = 0.5 * np.linalg.norm(np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0]), axis=1)
        return 2 * area / (a + b + c)

    def world_perturbations(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centres (K×3), axes (K×3×3, columns a1 a2 n) and radii (K×3) in rest space."""
        pert = self.perturbations
        e1, e2, n = self.frames()
        p = pert["patch"]
        X = self.vertices[self.triangles[p]]
        centers = np.einsum("kj,kjd->kd", pert["barycentric"], X) + pert["height"][:, None] * n[p]
        c, s = np.cos(pert["angle"])[:, None], np.sin(pert["angle"])[:, None]
        a1 = c * e1[p] + s * e2[p]
        a2 = -s * e1[p] + c * e2[p]
        return centers, np.stack([a1, a2, n[p]], axis=2), pert["radii"]

    def shapes(self) -> np.ndarray:
        """A_i = Σ_k a_k a_kᵀ / r_k² (K×3×3)."""
        _, axes, radii = self.world_perturbations()
        return np.einsum("kdj,kj,kej->kde", axes, 1.0 / radii**2, axes)

    def prism_heights(self) -> np.ndarray:
        """Height range [lo, hi] (P×2, m) of each patch's prism: it holds every support and every
        root of F' (|h| <= Σ|f_i|)."""
        pert = self.perturbations
        base = 1e-3 * self.inradius()
        lo, hi = -base.copy(), base.copy()
        p = pert["patch"]
        amp_sum = np.zeros(self.patch_count)
        np.add.at(amp_sum, p, np.abs(pert["amplitude"]))
        np.maximum.at(hi, p, pert["height"] + pert["radii"][:, 2])
        np.minimum.at(lo, p, pert["height"] - pert["radii"][:, 2])
        return np.stack([np.minimum(lo, -amp_sum) * 1.01, np.maximum(hi, amp_sum) * 1.01], axis=1)

    def surface_reach(self) -> np.ndarray:
        """Upper bounds (P×2, m) on how far each patch's surface reaches below (dents, column 0)
        and above (bumps, column 1) its base triangle, both >= 0, within about two grid cells
        (1/REACH_CELLS of the searched range) of the largest height the argument allows. The
        height h over a base point solves h = Σ f_i R_i(P + h n), and R_i at height h is at most
        its value on the perturbation's centre column, g_i(h) = (1 - ((h - height_i)/r3_i)²)³₊
        (its ellipsoid's other axes lie in the patch's plane); so a bump's h satisfies h <= G(h) =
        Σ_{f_i > 0} f_i g_i(h), and lies below min(Σ f_i, the highest support top height_i + r3_i).
        That range is searched on a grid, a cell ruled out where h - G(h) at its ends exceeds what
        its Lipschitz constant there allows (1 + 1.72 Σ f_i/r3_i over the supports meeting it)."""
        order, offsets = self.sorted_perturbations()
        reach = np.zeros((self.patch_count, 2))
        start = 0
        while start < self.patch_count:  # chunks of at most REACH_CHUNK patches and perturbations
            stop = int(np.searchsorted(offsets, offsets[start] + REACH_CHUNK, side="right")) - 1
            stop = min(max(stop, start + 1), start + REACH_CHUNK, self.patch_count)
            chunk = order[offsets[start]:offsets[stop]]
            for side, sign in ((0, -1.0), (1, 1.0)):
                reach[start:stop, side] = self._reach_bound(chunk, sign, start, stop - start)
            start = stop
        return reach

    def _reach_bound(self, perturbations: np.ndarray, sign: float, first_patch: int, patches: int) -> np.ndarray:
        """surface_reach's bound on one side (``sign`` 1: bumps, -1: dents) of the ``patches``
        patches from ``first_patch``, whose perturbations are ``perturbations`` (sorted by patch)."""
        pert = self.perturbations
        these = perturbations[sign * pert["amplitude"][perturbations] > 0]
        reach = np.zeros(patches)
        if these.size == 0:
            return reach
        patch, f = pert["patch"][these] - first_patch, np.abs(pert["amplitude"][these])
        centre, radius = sign * pert["height"][these], pert["radii"][these, 2]
        groups = np.flatnonzero(np.r_[True, patch[1:] != patch[:-1]])  # first perturbation of each patch
        owners = patch[groups]
        top = np.minimum(np.add.reduceat(f, groups), np.maximum.reduceat(centre + radius, groups)).clip(0.0)
        heights = top[:, None] * np.linspace(0.0, 1.0, REACH_CELLS + 1)  # per patch with perturbations
        rows = np.repeat(np.arange(len(groups)), np.diff(np.r_[groups, len(these)]))
        h = heights[rows]
        excess = heights - np.add.reduceat(
            f[:, None] * np.clip(1.0 - ((h - centre[:, None]) / radius[:, None]) ** 2, 0.0, None) ** 3, groups)
        # 1.72 >= max of 6u(1 - u²)² (at u = 1/√5), the slope of (1 - u²)³ in u
        meets = (centre[:, None] - radius[:, None] < h[:, 1:]) & (centre[:, None] + radius[:, None] > h[:, :-1])
        lipschitz = 1.0 + np.add.reduceat(1.72 * (f / radius)[:, None] * meets, groups)
        possible = excess[:, :-1] + excess[:, 1:] <= lipschitz * (top / REACH_CELLS)[:, None]
        highest = REACH_CELLS - 1 - np.argmax(possible[:, ::-1], axis=1)
        reach[owners] = heights[np.arange(len(groups)), highest + 1]
        return reach

    def vertex_clearance(self) -> np.ndarray:
        """Per base vertex (N,, m): the largest :meth:`surface_reach` of the patches around it,
        outward for a solid (its bumps), either side for a shell. Contact that keeps each vertex
        this far from a flat collider keeps the rest-shape surface between the vertices out of it
        (stretching a patch scales its heights; a curved collider adds the triangles' sagitta)."""
        reach = self.surface_reach()
        per_patch = reach[:, 1] if self.kind == "solid" else reach.max(axis=1)
        clearance = np.zeros(len(self.vertices))
        np.maximum.at(clearance, self.triangles, per_patch[:, None])
        return clearance

    # -- validation -----------------------------------------------------------------------
    def validate(self) -> None:
        """Refuse degenerate patches and malformed perturbations with one sentence naming the
        patch and the perturbation."""
        V, F = self.vertices, self.triangles
        if F.ndim != 2 or F.shape[1] != 3 or F.min(initial=0) < 0 or F.max(initial=0) >= len(V):
            raise FrepdInputError(f"{self.name}: patches must be vertex triples in [0, {len(V)})")
        if not np.all(np.isfinite(V)):
            raise FrepdInputError(f"{self.name}: base mesh vertices must be finite (found NaN or inf)")
        X = V[F]
        twice_area = np.linalg.norm(np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0]), axis=1)
        longest = np.max(np.linalg.norm(X - np.roll(X, 1, axis=1), axis=2), axis=1)
        bad = np.flatnonzero(twice_area <= 1e-12 * np.maximum(longest, 1e-300) ** 2)
        if bad.size:
            raise FrepdInputError(f"{self.name}: patch {int(bad[0])} has a degenerate (zero-area) base triangle; "
                                  "remove it from the mesh")
        pert = self.perturbations
        k = len(pert["patch"])
        shapes = {"patch": (k,), "barycentric": (k, 3), "height": (k,), "radii": (k, 3), "angle": (k,),
                  "amplitude": (k,)}
        for key, shape in shapes.items():
            if pert[key].shape != shape:
                raise FrepdInputError(f"{self.name}: perturbation field '{key}' must have shape {shape}, "
                                      f"got {pert[key].shape}")
        if k == 0:
            return
        for key in PERTURBATION_FIELDS[1:]:
            bad = np.flatnonzero(~np.isfinite(pert[key].reshape(k, -1)).all(axis=1))
            if bad.size:
                raise FrepdInputError(self._where(int(bad[0])) + f" has a non-finite '{key}'; give finite numbers")
        size = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
        for key in ("height", "radii", "amplitude"):
            bad = np.flatnonzero((np.abs(pert[key].reshape(k, -1)) > MAX_RELATIVE_SIZE * size).any(axis=1))
            if bad.size:
                value = float(np.abs(pert[key].reshape(k, -1)[bad[0]]).max())
                raise FrepdInputError(self._where(int(bad[0])) + f" has '{key}' {value:.3g} m, more than "
                                      f"{MAX_RELATIVE_SIZE:g} times the object's size ({size:.3g} m); "
                                      "give lengths in metres at the object's scale")
        out = np.flatnonzero((pert["patch"] < 0) | (pert["patch"] >= self.patch_count))
        if out.size:
            i = int(out[0])
            raise FrepdInputError(f"{self.name}: perturbation {i} refers to patch {int(pert['patch'][i])}, "
                                  f"outside [0, {self.patch_count})")
        bad = np.flatnonzero((pert["radii"] <= 0).any(axis=1))
        if bad.size:
            raise FrepdInputError(self._where(int(bad[0])) + " has a zero or negative radius; radii must be > 0")
        bary = pert["barycentric"]
        bad = np.flatnonzero((np.abs(bary.sum(axis=1) - 1) > 1e-9) | (bary < 0).any(axis=1))
        if bad.size:
            raise FrepdInputError(self._where(int(bad[0])) + " has barycentric coordinates that are negative "
                                  "or do not sum to 1")
        margin = self.support_margin()
        bad = np.flatnonzero(margin < SUPPORT_CLEARANCE * self.inradius()[pert["patch"]])
        if bad.size:
            raise FrepdInputError(self._where(int(bad[0])) + " has a support that leaves its patch's prism; "
                                  "shrink its radii or move its centre inwards")

    def _where(self, i: int) -> str:
        return f"{self.name}: perturbation {i} (patch {int(self.perturbations['patch'][i])})"

    def side_clearance(self) -> tuple[np.ndarray, np.ndarray]:
        """(distance, support), both K×3 (m): the distance of each ellipsoid's centre to its
        prism's three side planes, and the ellipsoid's extent towards each of them."""
        centers, axes, radii = self.world_perturbations()
        p = self.perturbations["patch"]
        X = self.vertices[self.triangles[p]]
        _, _, n = self.frames()
        distance, support = np.empty((len(p), 3)), np.empty((len(p), 3))
        for e in range(3):
            a, b = X[:, e], X[:, (e + 1) % 3]
            inward = np.cross(n[p], b - a)
            inward /= np.linalg.norm(inward, axis=1, keepdims=True)
            distance[:, e] = ((centers - a) * inward).sum(axis=1)
            support[:, e] = np.sqrt((radii**2 * np.einsum("kd,kdj->kj", inward, axes) ** 2).sum(axis=1))
        return distance, support

    def support_margin(self) -> np.ndarray:
        """Smallest clearance (m) between each ellipsoid and its prism's side planes."""
        distance, support = self.side_clearance()
        return (distance - support).min(axis=1)

    # -- device data ----------------------------------------------------------------------
    def sorted_perturbations(self) -> tuple[np.ndarray, np.ndarray]:
        """(order, offsets): perturbations sorted by patch and the CSR offsets (P+1)."""
        order = np.argsort(self.perturbations["patch"], kind="stable")
        offsets = np.zeros(self.patch_count + 1, dtype=np.int64)
        np.cumsum(np.bincount(self.perturbations["patch"], minlength=self.patch_count), out=offsets[1:])
        return order, offsets

    def rest_apex(self) -> np.ndarray:
        """Rest apex of every patch (P×3): the tet's fourth vertex, or centroid + sqrt(2A)·n."""
        X = self.vertices[self.triangles]
        if self.kind == "solid":
            return self.vertices[self.apex]
        c = np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0])
        twice_area = np.linalg.norm(c, axis=1, keepdims=True)
        return X.mean(axis=1) + c / twice_area * np.sqrt(twice_area)

    def frame_rest_inverse(self) -> np.ndarray:
        """Dm⁻¹ of every patch (P×3×3, 1/m): the inverse of the rest edge matrix [X2 - X1, X3 - X1, apex - X1]
        (:meth:`rest_apex`) that the frames Φ use."""
        X = self.vertices[self.triangles]
        Dm = np.stack([X[:, 1] - X[:, 0], X[:, 2] - X[:, 0], self.rest_apex() - X[:, 0]], axis=2)
        return np.linalg.inv(Dm)

    def add_to(self, builder, material, contact: bool = True, self_contact: bool = True) -> range:
        """Add the base mesh to a ModelBuilder: the tetrahedra (solid) or the triangles (shell),
        with contact offsets that keep the free-form surface between the vertices out of the
        colliders and other surfaces (:meth:`vertex_clearance`; plus half the thickness of a
        shell); ``contact`` / ``self_contact``: whether it touches other bodies / itself. Returns
        its particle range."""
        clearance = self.vertex_clearance()
        if self.kind == "solid":
            return builder.add_solid(self.vertices, self.tets, material, name=self.name, contact_offset=clearance,
                                     contact=contact, self_contact=self_contact)
        return builder.add_shell(self.vertices, self.triangles, material, name=self.name,
                                 contact_offset=clearance + 0.5 * material.thickness, contact=contact,
                                 self_contact=self_contact)

