"""Independent float64 references (numpy/scipy) for the tests."""

import numpy as np


def svd_polar(G: np.ndarray) -> np.ndarray:
    """Rotation of the polar decomposition by SVD, proper (det +1), for (..., 3, 3)."""
    U, _, Vt = np.linalg.svd(G)
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def strain_energy(rest: np.ndarray, tets: np.ndarray, q: np.ndarray, weight_density: float) -> float:
    """Σ (s V / 2) ‖G - R‖² with R from an SVD polar decomposition."""
    Dm = np.stack([rest[tets[:, k]] - rest[tets[:, 0]] for k in (1, 2, 3)], axis=2)
    Ds = np.stack([q[tets[:, k]] - q[tets[:, 0]] for k in (1, 2, 3)], axis=2)
    V = np.abs(np.linalg.det(Dm)) / 6
    G = Ds @ np.linalg.inv(Dm)
    return float((0.5 * weight_density * V * ((G - svd_polar(G)) ** 2).sum(axis=(1, 2))).sum())


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    Q, R = np.linalg.qr(rng.standard_normal((3, 3)))
    Q = Q * np.sign(np.diag(R))
    if np.linalg.det(Q) < 0:
        Q[:, 0] *= -1
    return Q


def free_form(obj, X: np.ndarray, patch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """F' and ∇F' of a PatchObject at points X (K×3) of the given patches, straight from the
    definition in docs/design.md, "Free-form patches" (float64): local frames → ellipsoids → Σ f Q³."""
    V, F = obj.vertices, obj.triangles
    pert = obj.perturbations
    values, grads = np.empty(len(X)), np.empty((len(X), 3))
    for k, (x, p) in enumerate(zip(X, patch, strict=True)):
        v1, v2, v3 = V[F[p]]
        n = np.cross(v2 - v1, v3 - v1)
        n /= np.linalg.norm(n)
        e1 = (v2 - v1) / np.linalg.norm(v2 - v1)
        e2 = np.cross(n, e1)
        value, grad = -n @ (x - v1), -n.copy()
        for i in np.flatnonzero(pert["patch"] == p):
            b = pert["barycentric"][i]
            c = b[0] * v1 + b[1] * v2 + b[2] * v3 + pert["height"][i] * n
            th = pert["angle"][i]
            axes = [np.cos(th) * e1 + np.sin(th) * e2, -np.sin(th) * e1 + np.cos(th) * e2, n]
            A = sum(np.outer(a, a) / r**2 for a, r in zip(axes, pert["radii"][i], strict=True))
            q = 1 - (x - c) @ A @ (x - c)
            if q > 0:
                value += pert["amplitude"][i] * q**3
                grad += pert["amplitude"][i] * 3 * q**2 * (-2 * A @ (x - c))
        values[k], grads[k] = value, grad
    return values, grads
